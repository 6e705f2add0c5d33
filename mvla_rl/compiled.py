"""Inference graphs compiled once per input shape, for modules that are overhead-bound at batch 1.

At batch 1 a policy call is many small kernels (a DiT over 9 tokens, a small UNet), so its
time goes to per-operation overhead, not arithmetic. ``CompiledCall(module, backend)`` runs
``module(*tensors)`` through a graph compiled for each input shape:

- ``"torchscript"``: ``torch.jit.trace`` (about a second); with ``frozen=True`` also
  ``freeze`` + ``optimize_for_inference`` (the weights folded in, linear layers on oneDNN);
- ``"inductor"``: ``torch.compile`` with inductor's C++ wrapper (tens of seconds, kept
  across processes by inductor's on-disk graph cache);
- ``"eager"``: the module itself.

A graph is used only where it is exact: without gradients and with the module in eval mode;
otherwise (training, RL log-probabilities) the module runs eagerly. An unfrozen graph reads
the module's parameters as they are; a frozen one holds them as constants, so its owner
calls ``refresh()`` (at the start of a denoising chain, say) to drop it once any weight has
changed (an optimiser step, ``load_state_dict``, a move to another device).
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from typing import Literal

import torch
from torch import Tensor, nn
from torch.utils._python_dispatch import _get_current_dispatch_mode

Backend = Literal["eager", "torchscript", "inductor"]
BACKENDS = ("eager", "torchscript", "inductor")


class CompiledCall:
    """``call(*tensors)`` equals ``module(*tensors)``; at most ``max_graphs`` graphs (one per
    input shape, the least recently used dropped)."""

    max_graphs = 8

    def __init__(
        self,
        module: nn.Module,
        backend: Backend,
        frozen: bool = False,
        owner: nn.Module | None = None,
        field: str = "backend",
    ):
        """``owner``: the module whose ``training`` flag decides (a wrapper's wrapped one;
        default ``module``); ``field``: the config field named in errors."""
        if backend not in BACKENDS:
            raise ValueError(f"unknown {field} {backend!r}: use 'eager', 'torchscript' or 'inductor'")
        self.module, self.backend, self.frozen = module, backend, frozen
        self.owner = module if owner is None else owner
        self._graphs: OrderedDict[tuple, object] = OrderedDict()
        self._stamp: tuple = ()

    def __getstate__(self) -> dict:  # copies and pickles (collector workers) rebuild their graphs
        return {**self.__dict__, "_graphs": OrderedDict(), "_stamp": ()}

    def usable(self) -> bool:
        """Inference only, and outside Python dispatch modes (``FlopCounterMode``, fake
        tensors), which see eager operators but not a traced graph's."""
        return (
            self.backend != "eager"
            and not torch.is_grad_enabled()
            and not self.owner.training
            and _get_current_dispatch_mode() is None
        )

    def refresh(self) -> None:
        """Drop the frozen graphs if any weight changed since they were built."""
        if not self.frozen:
            return
        stamp = tuple((p.data_ptr(), p._version) for p in self.module.parameters())
        if stamp != self._stamp:
            self._graphs.clear()
            self._stamp = stamp

    def __call__(self, *args: Tensor):
        if not self.usable():
            return self.module(*args)
        key = tuple((tuple(a.shape), a.dtype, a.device) for a in args)
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._graphs[key] = self._compile(args)
            while len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
        self._graphs.move_to_end(key)
        return graph(*args)

    def _compile(self, args: tuple[Tensor, ...]):
        self.module.eval()
        if self.backend == "inductor":
            return torch.compile(
                self.module, dynamic=False, options={"cpp_wrapper": True, "freezing": self.frozen}
            )
        with warnings.catch_warnings():  # shape checks in the module are constants of the traced shape
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(self.module, args, check_trace=False)
        if not self.frozen:
            return traced
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))

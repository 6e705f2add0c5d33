"""Compiled inference paths of the DiT's denoising step.

At batch 1 a denoising step is a few dozen small kernels (a DiT over 9 tokens), so its time
goes to per-operation overhead, not arithmetic. ``CompiledDenoiser`` runs
``DiT.denoise`` through a graph compiled once per input shape:

- ``"torchscript"``: ``torch.jit.trace`` + ``freeze`` + ``optimize_for_inference`` (the
  weights folded in, linear layers on oneDNN); a trace takes about a second.
- ``"inductor"``: ``torch.compile`` with inductor's C++ wrapper and frozen weights; tens of
  seconds to compile, kept across processes by inductor's on-disk graph cache.

Either is used only where it is exact: without gradients and in eval mode; otherwise
(training, RL log-probabilities) the eager step runs. Compiled graphs hold the weights as
constants, so they are dropped when any weight has changed (an optimiser step,
``load_state_dict``, a move to another device) at the start of a denoising chain (a new
set of perceptual keys and values), and rebuilt.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from typing import Literal

import torch
from torch import Tensor, nn

from mvla_rl.action.dit import DiT, KeysValues

Backend = Literal["eager", "torchscript", "inductor"]


class _Flat(nn.Module):
    """``DiT.denoise`` with the per-block keys and values as flat tensor arguments (what
    tracing and freezing take)."""

    def __init__(self, model: DiT):
        super().__init__()
        self.model = model

    def forward(self, noisy: Tensor, tau: Tensor, cognitive: Tensor, *kv: Tensor) -> Tensor:
        return self.model.denoise(noisy, tau, cognitive, list(zip(kv[0::2], kv[1::2], strict=True)))


class CompiledDenoiser:
    """``denoiser(noisy, tau, cognitive, kv)`` equals ``model.denoise(...)``; compiled
    graphs per input shape (at most ``max_graphs``, least recently used dropped)."""

    max_graphs = 8

    def __init__(self, model: DiT, backend: Backend):
        if backend not in ("eager", "torchscript", "inductor"):
            raise ValueError(f"unknown action.denoiser {backend!r}: use 'eager', 'torchscript' or 'inductor'")
        self.model = model
        self.backend = backend
        self._graphs: OrderedDict[tuple, object] = OrderedDict()
        self._stamp: tuple = ()
        self._chain: KeysValues | None = None  # the keys and values of the chain last run

    def __getstate__(self) -> dict:  # copies and pickles (collector workers) rebuild their graphs
        return {**self.__dict__, "_graphs": OrderedDict(), "_stamp": (), "_chain": None}

    def usable(self) -> bool:
        return self.backend != "eager" and not torch.is_grad_enabled() and not self.model.training

    def __call__(self, noisy: Tensor, tau: Tensor, cognitive: Tensor, kv: KeysValues) -> Tensor:
        if not self.usable():
            return self.model.denoise(noisy, tau, cognitive, kv)
        flat = [t for pair in kv for t in pair]
        args = (noisy, tau, cognitive, *flat)
        if kv is not self._chain:  # a new chain (its keys and values): have the weights changed?
            self._chain = kv
            stamp = tuple((p.data_ptr(), p._version) for p in self.model.parameters())
            if stamp != self._stamp:
                self._graphs.clear()
                self._stamp = stamp
        key = tuple((tuple(a.shape), a.dtype, a.device) for a in args)
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._graphs[key] = self._compile(args)
            while len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
        self._graphs.move_to_end(key)
        return graph(*args)

    def _compile(self, args: tuple[Tensor, ...]):
        flat = _Flat(self.model).eval()
        if self.backend == "inductor":
            return torch.compile(flat, dynamic=False, options={"cpp_wrapper": True, "freezing": True})
        with warnings.catch_warnings():  # the row check in denoise is a constant of the traced shape
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(flat, args, check_trace=False)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))

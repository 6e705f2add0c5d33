"""The DiT's denoising step in inference as a compiled graph (``mvla_rl.compiled``).

``CompiledDenoiser(model, backend)(noisy, tau, cognitive, kv)`` equals
``model.denoise(...)``: a frozen graph per input shape (the weights folded in, which on a
CPU makes the step's small linear layers fastest), checked against the weights once per
denoising chain (a new set of perceptual keys and values).
"""

from __future__ import annotations

from torch import Tensor, nn

from mvla_rl.action.dit import DiT, KeysValues
from mvla_rl.compiled import Backend, CompiledCall


class _Flat(nn.Module):
    """``DiT.denoise`` with the per-block keys and values as flat tensor arguments (what
    tracing and freezing take)."""

    def __init__(self, model: DiT):
        super().__init__()
        self.model = model

    def forward(self, noisy: Tensor, tau: Tensor, cognitive: Tensor, *kv: Tensor) -> Tensor:
        return self.model.denoise(noisy, tau, cognitive, list(zip(kv[0::2], kv[1::2], strict=True)))


class CompiledDenoiser:
    def __init__(self, model: DiT, backend: Backend):
        self.model = model
        self.call = CompiledCall(_Flat(model), backend, frozen=True, owner=model, field="execution.compiled")
        self._chain: KeysValues | None = None  # the keys and values of the chain last run

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_chain": None}

    def usable(self) -> bool:
        return self.call.usable()

    @property
    def _graphs(self):
        return self.call._graphs

    def __call__(self, noisy: Tensor, tau: Tensor, cognitive: Tensor, kv: KeysValues) -> Tensor:
        if not self.usable():
            return self.model.denoise(noisy, tau, cognitive, kv)
        if kv is not self._chain:  # a new chain: have the weights changed?
            self._chain = kv
            self.call.refresh()
        return self.call(noisy, tau, cognitive, *(t for pair in kv for t in pair))

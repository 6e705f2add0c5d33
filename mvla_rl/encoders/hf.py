"""Pretrained backbones from a local Hugging Face directory (no downloads).

``HFVision`` wraps transformers' ``Dinov2Model`` or ``SiglipVisionModel``; ``HFCognition``
wraps a causal LM (``LlamaModel``, ``Qwen2Model``, ... through ``AutoModel``) with its own
tokeniser. Both return what the built-in modules return, so the rest of the policy is
unchanged.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_MEAN_STD = {
    "dino": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
    "siglip": ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)),
}


def _local(path: str | Path) -> str:
    p = Path(path)
    if not (p / "config.json").exists():
        raise FileNotFoundError(f"{p} is not a local Hugging Face checkpoint (no config.json)")
    return str(p)


def _transformers():
    """The ``transformers`` package (the optional ``hf`` extra), or an error naming it."""
    try:
        import transformers
    except ModuleNotFoundError as e:
        raise ModuleNotFoundError(
            'Hugging Face backbones need transformers: pip install "mvla_rl[hf]"'
        ) from e
    return transformers


class HFVision(nn.Module):
    """Image [B, 3, H, W] in [0, 1] -> patch tokens [B, grid*grid, hidden] (CLS/registers dropped)."""

    def __init__(self, path: str | Path, kind: str):
        super().__init__()
        transformers = _transformers()
        cls = {"dino": transformers.Dinov2Model, "siglip": transformers.SiglipVisionModel}[kind]
        self.model = cls.from_pretrained(_local(path), local_files_only=True)
        config = self.model.config
        self.kind = kind
        self.image_size = config.image_size
        self.grid = config.image_size // config.patch_size
        self.width = config.hidden_size
        self.skip = 1 + getattr(config, "num_register_tokens", 0) if kind == "dino" else 0
        mean, std = _MEAN_STD[kind]
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        x = F.interpolate(
            images, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False
        )
        out = self.model(pixel_values=(x - self.mean) / self.std).last_hidden_state
        return out[:, self.skip :]


class HFCognition(nn.Module):
    """A local causal LM: c = its last hidden state at the EOS appended to the prompt."""

    def __init__(self, path: str | Path, visual_width: int):
        super().__init__()
        transformers = _transformers()
        self.lm = transformers.AutoModel.from_pretrained(_local(path), local_files_only=True)
        self.tokenizer = transformers.AutoTokenizer.from_pretrained(_local(path), local_files_only=True)
        if self.tokenizer.eos_token_id is None:
            raise ValueError(f"the tokenizer in {path} has no EOS token")
        self.width = self.lm.config.hidden_size
        self.visual_proj = nn.Linear(visual_width, self.width)

    def forward(self, visual: Tensor, prompts: list[str]) -> Tensor:
        eos = self.tokenizer.eos_token_id
        pad = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else eos
        rows = [self.tokenizer(p, add_special_tokens=False)["input_ids"] + [eos] for p in prompts]
        n = max(len(r) for r in rows)
        ids = torch.full((len(rows), n), pad, dtype=torch.long, device=visual.device)
        mask = torch.zeros((len(rows), n), dtype=torch.long, device=visual.device)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
            mask[i, : len(r)] = 1
        v = self.visual_proj(visual)
        embeds = torch.cat([v, self.lm.get_input_embeddings()(ids).to(v.dtype)], 1)
        attention = torch.cat([torch.ones(v.shape[:2], dtype=torch.long, device=v.device), mask], 1)
        h = self.lm(inputs_embeds=embeds, attention_mask=attention).last_hidden_state
        last = v.shape[1] + mask.sum(1) - 1
        return h[torch.arange(h.shape[0], device=h.device), last]

"""The vision-language-cognition module (paper Sec. III-B)."""

from __future__ import annotations

import functools
import math
import zlib

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvla_rl.config import PolicyConfig
from mvla_rl.encoders.cognitive import BuiltinCognition
from mvla_rl.encoders.hf import HFCognition, HFVision
from mvla_rl.encoders.perceptual import SEBottleneck
from mvla_rl.encoders.tokenizer import PromptTokenizer, make_tokenizer
from mvla_rl.encoders.vit import PatchViT


class VisionLanguageCognition(nn.Module):
    """Images (one uint8 [B, 3, H, W] per camera) + instructions -> (p, c).

    p [B, views * N_p, d_p]: per view, DINO- and SigLIP-style patch tokens concatenated
    along channels, then the SE bottleneck. c [B, d_c]: the LM's EOS hidden state over
    [projected visual tokens of every view; "What action should the robot take to ...?"].
    ``perception.instruction_film``: p scaled and shifted by a projection of c.
    ``vision.instruction_film``: each from-scratch tower's stem features scaled and shifted
    by a projection of the instruction's words (``InstructionWords``), before the towers.
    """

    def __init__(self, cfg: PolicyConfig, tokenizer: PromptTokenizer | None = None):
        """``tokenizer``: the built-in LM's (a checkpoint's own); default from ``cfg``."""
        super().__init__()
        v, pc, cc = cfg.vision, cfg.perception, cfg.cognition

        def vit(width: int) -> PatchViT:
            return PatchViT(v.image_size, v.patch_size, width, v.depth, v.heads, v.stem, v.stem_channels)

        self.dino = HFVision(v.dino_path, "dino") if v.dino_path else vit(v.dino_width)
        self.siglip = HFVision(v.siglip_path, "siglip") if v.siglip_path else vit(v.siglip_width)
        self.grid = self.dino.grid
        raw = self.dino.width + self.siglip.width
        self.perception = SEBottleneck(raw, pc.hidden, pc.se_reduction, pc.width)
        pool = int(math.isqrt(cc.visual_tokens)) if cc.visual_tokens else self.grid  # square: CognitionConfig
        self.pool = pool
        visual = len(v.cameras) * pool * pool
        if cc.lm_path:
            self.cognition = HFCognition(cc.lm_path, raw)
        else:
            tokenizer = tokenizer or make_tokenizer(cc.tokenizer, cc.max_prompt_tokens)
            self.cognition = BuiltinCognition(
                raw, cc.width, cc.depth, cc.heads, tokenizer, cc.vocab_size, visual, cc.layout
            )
        self.prompt = cc.prompt
        self.tokens_per_view = self.grid * self.grid
        self.perceptual_width = pc.width
        self.cognitive_width = self.cognition.width
        self.film = _zero_linear(self.cognitive_width, 2 * pc.width) if pc.instruction_film else None
        self.words = InstructionWords(v.film_width) if v.instruction_film else None
        if self.words is not None:  # config validation: only from-scratch towers take a FiLM
            self.tower_films = nn.ModuleList(
                _zero_linear(v.film_width, 2 * t.film_channels) for t in (self.dino, self.siglip)
            )

    def _raw(self, image: Tensor, words: Tensor | None = None) -> Tensor:
        """``words [B, film_width]``: each image's instruction embedding (``vision.instruction_film``)."""
        x = image.float() / 255.0
        if words is None:
            a, b = self.dino(x), self.siglip(x)
        else:
            films = (f(words) for f in self.tower_films)
            a, b = (tower(x, f) for tower, f in zip((self.dino, self.siglip), films, strict=True))
        if a.shape[1] != b.shape[1]:  # HF towers with different patch grids: match the DINO grid
            b = _resize_grid(b, self.grid)
        return torch.cat([a, b], -1)

    def forward(
        self, images: list[Tensor], instructions: list[str], frames: int = 1
    ) -> tuple[Tensor, Tensor]:
        """``frames`` > 1: each camera batch holds that many consecutive frames per row
        ([B * frames, 3, H, W], oldest first; a frame stack): p for every frame
        [B * frames, ...], c [B, d_c] of the newest only, so the LM (most of the encoder's
        arithmetic) runs once per row, not once per frame, and the towers once per
        distinct frame (see ``_distinct``). ``instructions``: B strings."""
        words = None if self.words is None else self.words(instructions, images[0].device)
        if frames == 1:
            raws = [self._raw(img, words) for img in images]
            p = torch.cat([self.perception(r, self.grid) for r in raws], 1)
        else:
            ps, raws = zip(*(self._distinct(img, frames, words) for img in images), strict=True)
            p = torch.cat(ps, 1)
        visual = torch.cat([_resize_grid(r, self.pool) if self.pool != self.grid else r for r in raws], 1)
        c = self.cognition(visual, [self.prompt.format(instruction=s) for s in instructions])
        if self.film is not None:  # p [B * frames, N, d_p], c [B, d_c]
            scale, shift = self.film(c).repeat_interleave(frames, 0).unsqueeze(1).chunk(2, -1)
            p = p * (1 + scale) + shift
        return p, c

    def _distinct(self, image: Tensor, frames: int, words: Tensor | None) -> tuple[Tensor, Tensor]:
        """p of every frame of a stacked camera batch ``image`` [B * frames, 3, H, W] and the
        raw tokens of each row's newest frame (for the LM), each distinct frame encoded
        once. The rows of a frame stack share most of their frames (in a training window
        row t holds frames t-k+1..t; at reset all k are the first), so a batch of B * k
        frames holds about B + k distinct ones. Exact: the towers and the bottleneck read
        each frame alone (no batch statistics). With ``words [B, film_width]`` (the towers
        read the instruction) a frame is distinct per row's instruction."""
        key = image.flatten(1)
        if words is not None:  # the row's index joins the frame's bytes
            row = torch.arange(words.shape[0], device=image.device).repeat_interleave(frames)
            key = torch.cat([key.long(), row[:, None]], 1)
        distinct, inverse = torch.unique(key, dim=0, return_inverse=True)
        pixels = distinct[:, : image[0].numel()].to(image.dtype).view(-1, *image.shape[1:])
        raw = self._raw(pixels, None if words is None else words[distinct[:, -1]])
        return self.perception(raw, self.grid)[inverse], raw[inverse.view(-1, frames)[:, -1]]


class InstructionWords(nn.Module):
    """Instructions (B strings) -> [B, width]: the mean of a learned embedding of each word,
    words hashed into ``buckets`` slots (CRC-32 of the lower-cased word, so the same slot in
    every process and checkpoint, any word welcome). A bag of words: what the instruction
    names, for conditioning the image towers before the LM has seen the image."""

    def __init__(self, width: int, buckets: int = 1024):
        super().__init__()
        self.buckets = buckets
        self.embed = nn.EmbeddingBag(buckets + 1, width, mode="mean", padding_idx=buckets)

    def forward(self, instructions: list[str], device: torch.device) -> Tensor:
        rows = [_word_ids(t, self.buckets) for t in instructions]
        ids = torch.full((len(rows), max(map(len, rows))), self.buckets, dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
        return self.embed(ids.to(device))


@functools.lru_cache(maxsize=1024)
def _word_ids(text: str, buckets: int) -> tuple[int, ...]:
    words = text.lower().replace(",", " ").replace(".", " ").split() or [""]
    return tuple(zlib.crc32(w.encode()) % buckets for w in words)


def _zero_linear(width_in: int, width_out: int) -> nn.Linear:
    """A linear layer whose output starts at zero (a FiLM that starts as the identity)."""
    layer = nn.Linear(width_in, width_out)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def _resize_grid(tokens: Tensor, grid: int) -> Tensor:
    b, n, c = tokens.shape
    side = int(math.isqrt(n))
    x = tokens.transpose(1, 2).reshape(b, c, side, side)
    return F.adaptive_avg_pool2d(x, grid).flatten(2).transpose(1, 2)

"""Pure tensor operations on one memory stream (bank in, bank out), batched.

A stream is ``entries [B, L, N, D]``, ``times [B, L]`` (episode step of each entry) and
``valid [B, L]``. Valid entries are kept compact and in time order: the first
``valid.sum()`` slots. No Python loops over the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def adjacent_similarity(entries: Tensor) -> Tensor:
    """Cosine similarity of temporally adjacent entries [B, M, N, D] -> [B, M - 1]
    (per token over channels, averaged over the N tokens)."""
    return F.cosine_similarity(entries[:, :-1], entries[:, 1:], dim=-1).mean(-1)


def write(
    entries: Tensor,
    times: Tensor,
    valid: Tensor,
    new: Tensor,
    t: Tensor,
    consolidation: str = "merge",
    merged_timestep: str = "earliest",
) -> tuple[Tensor, Tensor, Tensor]:
    """Append ``new [B, N, D]`` written at step ``t [B]``; consolidate where full.

    Not full: the entry goes to the first free slot. Full (L entries), ``merge``: of the
    L + 1 entries, the most similar adjacent pair is averaged into the earlier slot and
    the later one dropped (the merged timestep is the earlier one, or the mean);
    ``fifo``: the oldest entry is dropped. Capacity is never exceeded.
    """
    b, cap = valid.shape
    new = new.detach().to(entries.dtype)
    t = t.to(times.dtype)
    slots = torch.arange(cap, device=valid.device).expand(b, cap)
    count = valid.sum(-1)
    full = (count >= cap).view(b, 1)

    at = slots == count.view(b, 1)
    grown = torch.where(at[..., None, None], new[:, None], entries)
    grown_t = torch.where(at, t.view(b, 1), times)
    grown_valid = slots <= count.view(b, 1)

    ext = torch.cat([entries, new[:, None]], 1)
    ext_t = torch.cat([times, t.view(b, 1)], 1)
    if consolidation == "fifo":
        kept, kept_t = ext[:, 1:], ext_t[:, 1:]
    elif consolidation == "merge":
        i = adjacent_similarity(ext).argmax(-1).view(b, 1)  # merge slots i and i + 1
        src = slots + (slots > i).long()
        kept = torch.gather(ext, 1, src[..., None, None].expand(-1, -1, *ext.shape[2:]))
        kept_t = torch.gather(ext_t, 1, src)
        rows = torch.arange(b, device=ext.device)
        merged = (ext[rows, i[:, 0]] + ext[rows, i[:, 0] + 1]) / 2
        first, second = ext_t[rows, i[:, 0]], ext_t[rows, i[:, 0] + 1]
        merged_t = first if merged_timestep == "earliest" else (first + second) / 2
        kept = torch.where((slots == i)[..., None, None], merged[:, None], kept)
        kept_t = torch.where(slots == i, merged_t.view(b, 1), kept_t)
    else:
        raise ValueError(f"unknown consolidation {consolidation!r}: use 'merge' or 'fifo'")

    out = torch.where(full[..., None, None], kept, grown)
    out_t = torch.where(full, kept_t, grown_t)
    out_valid = torch.where(full, torch.ones_like(valid), grown_valid)
    return out, out_t, out_valid


def clear(entries: Tensor, times: Tensor, valid: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Empty the streams of the batch rows where ``mask [B]`` is set."""
    keep = ~mask.view(-1, 1)
    return (
        entries * keep[..., None, None].to(entries.dtype),
        times * keep.to(times.dtype),
        valid & keep,
    )

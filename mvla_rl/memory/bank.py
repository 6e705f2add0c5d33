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
    unit = F.normalize(entries, dim=-1)
    return (unit[:, :-1] * unit[:, 1:]).sum(-1).mean(-1)


def write(
    entries: Tensor,
    times: Tensor,
    valid: Tensor,
    new: Tensor,
    t: Tensor,
    consolidation: str = "merge",
    merged_timestep: str = "earliest",
    detach: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Append ``new [B, N, D]`` written at step ``t [B]``; consolidate where full.
    ``detach``: the written entry carries no gradient (no backpropagation through time).

    Not full: the entry goes to the first free slot. Full (L entries), ``merge``: of the
    L + 1 entries, the most similar adjacent pair is averaged into the earlier slot and
    the later one dropped (the merged timestep is the earlier one, or the mean);
    ``fifo``: the oldest entry is dropped. Capacity is never exceeded.
    """
    if consolidation not in ("merge", "fifo"):
        raise ValueError(f"unknown consolidation {consolidation!r}: use 'merge' or 'fifo'")
    b, cap = valid.shape
    new = (new.detach() if detach else new).to(entries.dtype)
    t = t.to(times.dtype).view(b, 1)
    slots = torch.arange(cap, device=valid.device).expand(b, cap)
    count = valid.sum(-1, keepdim=True)
    full = count >= cap
    all_full, none_full = bool(full.all()), not bool(full.any())  # the common cases compute one branch

    if not all_full:
        at = slots == count
        grown = torch.where(at[..., None, None], new[:, None], entries)
        grown_t = torch.where(at, t, times)
        grown_valid = slots <= count
        if none_full:
            return grown, grown_t, grown_valid

    ext = torch.cat([entries, new[:, None]], 1)
    ext_t = torch.cat([times, t], 1)
    if consolidation == "fifo":
        kept, kept_t = ext[:, 1:], ext_t[:, 1:]
    else:
        i = adjacent_similarity(ext).argmax(-1, keepdim=True)  # merge slots i and i + 1
        src = slots + (slots > i).long()
        kept = torch.gather(ext, 1, src[..., None, None].expand(-1, -1, *ext.shape[2:]))
        kept_t = torch.gather(ext_t, 1, src)
        rows = torch.arange(b, device=ext.device)
        first, second = ext[rows, i[:, 0]], ext[rows, i[:, 0] + 1]
        kept[rows, i[:, 0]] = (first + second) / 2
        t_first, t_second = ext_t[rows, i[:, 0]], ext_t[rows, i[:, 0] + 1]
        kept_t[rows, i[:, 0]] = t_first if merged_timestep == "earliest" else (t_first + t_second) / 2
    if all_full:
        return kept, kept_t, torch.ones_like(valid)
    out = torch.where(full[..., None, None], kept, grown)
    return out, torch.where(full, kept_t, grown_t), torch.where(full, torch.ones_like(valid), grown_valid)


def clear(entries: Tensor, times: Tensor, valid: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Empty the streams of the batch rows where ``mask [B]`` is set."""
    if not bool(mask.any()):  # most steps of a rollout: nothing to copy
        return entries, times, valid
    keep = ~mask.view(-1, 1)
    return (
        entries * keep[..., None, None].to(entries.dtype),
        times * keep.to(times.dtype),
        valid & keep,
    )

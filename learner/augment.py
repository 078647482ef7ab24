"""DrQ's random shift, made rectangular: replicate-pad by `pad` pixels, then
crop a random H x W window. DrQ's and DrQ-v2's versions assume square images;
ours are 144 x 256 or 36 x 64. One shift per sample, shared by its T frames,
so the window stays a consistent (shifted) view of one scene."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(frames: torch.Tensor, pad: int, generator: torch.Generator | None = None,
                 shifts: torch.Tensor | None = None) -> torch.Tensor:
    """frames (B, T, H, W), any dtype -> the same shape, each sample shifted by
    an integer (dy, dx) in [-pad, pad]. `shifts` (B, 2) in [0, 2*pad] may be
    given (tests); otherwise they are drawn from `generator`."""
    b, t, h, w = frames.shape
    if pad == 0:
        return frames
    if shifts is None:
        shifts = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator, device=frames.device)
    padded = F.pad(frames.float(), (pad, pad, pad, pad), mode="replicate")
    rows = shifts[:, 0, None] + torch.arange(h, device=frames.device)  # (B, H)
    cols = shifts[:, 1, None] + torch.arange(w, device=frames.device)  # (B, W)
    idx_b = torch.arange(b, device=frames.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[idx_b, rows[:, :, None], cols[:, None, :]]  # (B, H, W, T)
    return out.permute(0, 3, 1, 2).to(frames.dtype)

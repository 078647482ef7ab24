"""DrQ's random shift, made rectangular: replicate-pad by `pad` pixels, then
crop a random H x W window. DrQ's and DrQ-v2's versions assume square images;
ours are 144 x 256 or 36 x 64. One shift per sample, shared by its T frames,
so the window stays a consistent (shifted) view of one scene.

The crop is one slice per sample of the padded uint8 batch: the same pixels
as a gather with advanced indexing, at a fraction of its cost (no index
tensors, no float copy of the batch), which matters because every update
shifts four batches (docs/performance.md, "Learner speed")."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(frames: torch.Tensor, pad: int, generator: torch.Generator | None = None,
                 shifts: torch.Tensor | None = None) -> torch.Tensor:
    """frames (B, T, H, W), any dtype -> the same shape and dtype, each sample
    shifted by an integer (dy, dx) in [-pad, pad]. `shifts` (B, 2) in
    [0, 2*pad] may be given (tests); otherwise they are drawn from `generator`."""
    b, t, h, w = frames.shape
    if pad == 0:
        return frames
    if shifts is None:
        shifts = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator, device=frames.device)
    padded = F.pad(frames, (pad, pad, pad, pad), mode="replicate")
    out = torch.empty_like(frames)
    for i, (dy, dx) in enumerate(shifts.tolist()):
        out[i] = padded[i, :, dy:dy + h, dx:dx + w]
    return out

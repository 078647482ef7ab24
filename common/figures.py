"""Figures a person looks at: written as PNG with matplotlib's Agg backend
(no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def env_figure(top: np.ndarray, depth_m: np.ndarray, title: str, out: Path, far: float) -> None:
    """Top view beside one depth frame (metres, near = dark)."""
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.4]})
    ax0.imshow(top)
    ax0.set_title("top view (start green, goal red, path blue)")
    ax0.axis("off")
    im = ax1.imshow(depth_m, cmap="viridis", vmin=0.0, vmax=far)
    ax1.set_title(f"depth camera {depth_m.shape[1]}x{depth_m.shape[0]}")
    ax1.axis("off")
    fig.colorbar(im, ax=ax1, fraction=0.03, label="depth (m)")
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)

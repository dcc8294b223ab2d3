"""The calibration report's pictures (matplotlib, Agg): per camera the coverage of the image by the keypoints and
board corners used, the rig seen from above with the person's path, and the synchronization curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_coverage(
    path: Path, camera: str, size: tuple[int, int], keypoints_uv: np.ndarray, board_uv: np.ndarray | None, title: str
) -> Path:
    """Keypoints (and board corners) used, over the image rectangle (image y down)."""
    plt = _plt()
    w, h = size
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * h / w + 0.6), dpi=100)
    ax.add_patch(plt.Rectangle((0, 0), w, h, fill=False, color="k", lw=1))
    if keypoints_uv is not None and len(keypoints_uv):
        ax.scatter(keypoints_uv[:, 0], keypoints_uv[:, 1], s=2, alpha=0.3, c="tab:blue", label="body keypoints")
    if board_uv is not None and len(board_uv):
        ax.scatter(board_uv[:, 0], board_uv[:, 1], s=3, alpha=0.5, c="tab:orange", label="board corners")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_title(f"{camera}: {title}", fontsize=9)
    ax.legend(loc="upper right", fontsize=7, markerscale=4)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_rig_top(
    path: Path,
    names: list[str],
    R: np.ndarray,
    t: np.ndarray,
    path_xz: np.ndarray | None,
    title: str,
    path_label: str = "person (mid hip)",
) -> Path:
    """The cameras (centres, viewing directions) and the person's path (or the board's positions, `path_label`)
    from above: world x right, z up the page (y points down into the floor, Panoptic)."""
    plt = _plt()
    C = -np.einsum("vba,vb->va", R, t)
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=100)
    if path_xz is not None and len(path_xz):
        style = "-" if path_label.startswith("person") else "s"
        ax.plot(path_xz[:, 0], path_xz[:, 1], style, color="tab:green", lw=1, ms=3, label=path_label)
    span = max(np.ptp(C[:, [0, 2]], axis=0).max(), 1.0)
    for n, c, r in zip(names, C, R):
        d = r[2]
        ax.arrow(c[0], c[2], 0.12 * span * d[0], 0.12 * span * d[2], head_width=0.02 * span, color="tab:blue")
        ax.plot(c[0], c[2], "o", color="tab:blue")
        ax.annotate(n, (c[0], c[2]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.plot(0, 0, "k+", ms=10, label="origin (on the floor)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_sync(result, names: list[str], path: Path) -> Path:
    """Per camera: the motion correlation and the reprojection error over the offsets."""
    plt = _plt()
    n = max(1, len(result.offsets))
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n), dpi=100, squeeze=False)
    for ax, o in zip(axes[:, 0], result.offsets):
        m = (len(o.correlation) - 1) // 2
        ax.plot(np.arange(-m, m + 1), o.correlation, color="tab:blue", lw=1)
        ax.set_ylabel("correlation", color="tab:blue", fontsize=8)
        ax2 = ax.twinx()
        d = np.array(sorted(o.cost))
        ax2.plot(d, [o.cost[k] for k in d], ".-", color="tab:red", lw=1, ms=3)
        ax2.set_ylabel("reprojection (px)", color="tab:red", fontsize=8)
        ax.axvline(o.offset, color="k", ls="--", lw=0.8)
        ax.set_title(
            f"{names[o.camera]} vs {names[result.reference]}: offset {o.offset} ({o.subframe:+.2f})", fontsize=9
        )
    axes[-1, 0].set_xlabel("offset (frames)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


__all__ = ["plot_coverage", "plot_rig_top", "plot_sync"]

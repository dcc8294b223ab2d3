"""The evaluation figures of the report (matplotlib, Agg): per frame and per stage, one colour per stage; each has a
title, labelled axes with units, and a one-line caption in the report (`FIGURES`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

GROUP_NAMES = ("body", "hands", "face")
FIGURES = (
    (
        "errors_per_frame.png",
        "Keypoint error of body, hands and face against the ground truth, and the distance between "
        "the fitted and the true surface, per frame (mm, log scale), one line per stage.",
    ),
    (
        "acceleration_per_frame.png",
        "Per group, the acceleration error against the ground truth (where there is one) "
        "and the jitter, the mean |acceleration| of the keypoints, per frame (mm/frame², log scale).",
    ),
    (
        "bone_cv.png",
        "How much the length of each limb's bone varies over the sequence (coefficient of variation, %, "
        "mean and max over the limbs): a real person's does not; a fitted identity keeps it near 0.",
    ),
    (
        "reprojection_per_camera.png",
        "Median distance between each stage's keypoints projected into each camera and "
        "that camera's 2D detections, per group (px, log scale): a camera far above the others is miscalibrated or "
        "badly detected.",
    ),
    (
        "joint_uncertainty.png",
        "How sure the final fit is of its joints: per group, the RMS per-axis standard "
        "deviation of the joint_uncertainty stage per frame (mm) with its 95 % half-width (1.96 std), and, with ground "
        "truth, the RMS per-axis error; the title gives the share of errors within the 95 % interval.",
    ),
)
"""(file under figures/, its caption in the report), in the report's order."""


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colours(results: dict[str, dict], stage_order: tuple[str, ...]) -> dict[str, str]:
    """One colour per stage in every figure; a pseudo-stage '<stage>+...' gets a colour after the stages'."""
    colours = {stage: f"C{i}" for i, stage in enumerate(stage_order)}
    extra = [s for s in results if s not in colours]
    for j, s in enumerate(extra):
        colours[s] = "black" if s == "gt" else f"C{(len(stage_order) + j) % 10}"
    return colours


def errors_per_frame(results: dict[str, dict], path: Path, colours: dict[str, str]) -> Path | None:
    """Keypoint error per group and surface error per frame (mm, log scale); None without ground truth."""
    metrics = [
        ("body_mm", "body keypoints"),
        ("hands_mm", "hand keypoints"),
        ("face_mm", "face keypoints"),
        ("surface_mm", "surface (mean of both directions)"),
    ]
    metrics = [(m, t) for m, t in metrics if any(m in r["per_frame"] for r in results.values())]
    if not metrics:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(metrics), 1, figsize=(9, 2.6 * len(metrics)), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for ax, (m, title) in zip(axes, metrics):
        for stage, r in results.items():
            pf = r["per_frame"]
            if m in pf:
                x = pf["surface_frame"] if m == "surface_mm" else pf["frame"]
                ax.plot(x, pf[m], marker=".", label=stage, color=colours.get(stage))
        ax.set_yscale("log")  # the torso phase is centimetres off, the final fits millimetres
        ax.set_ylabel("mm (log)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("frame")
    fig.suptitle("Error against the ground truth per frame", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def acceleration_per_frame(results: dict[str, dict], path: Path, colours: dict[str, str]) -> Path | None:
    """Per group, acceleration error per frame (with ground truth) and jitter per frame (mm/frame²)."""
    kinds = [k for k in ("accel", "jitter") if any(f"{k}_body_mm" in r["per_frame"] for r in results.values())]
    if not kinds:
        return None
    plt = _plt()
    fig, axes = plt.subplots(
        len(GROUP_NAMES), len(kinds), figsize=(7 * len(kinds), 2.6 * len(GROUP_NAMES)), sharex=True, squeeze=False
    )
    titles = {"accel": "acceleration error", "jitter": "jitter |acceleration|"}
    for j, kind in enumerate(kinds):
        for i, g in enumerate(GROUP_NAMES):
            ax = axes[i, j]
            for stage, r in results.items():
                y = r["per_frame"].get(f"{kind}_{g}_mm")
                if y is not None and np.isfinite(np.asarray(y, float)).any():
                    ax.plot(r["per_frame"]["frame"], y, marker=".", ms=3, lw=1, label=stage, color=colours.get(stage))
            ax.set_yscale("log")
            ax.set_ylabel("mm/frame² (log)")
            ax.set_title(f"{g}: {titles[kind]}", fontsize=10)
            ax.grid(alpha=0.3)
        axes[-1, j].set_xlabel("frame")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle("Acceleration error and jitter per frame", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def bone_cv(results: dict[str, dict], path: Path, colours: dict[str, str]) -> Path | None:
    """Bar chart per stage of the bone-length CV over the body limbs: mean and max (%)."""
    stages = [s for s, r in results.items() if np.isfinite(r.get("bone_cv_limbs_pct", np.nan))]
    if not stages:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(stages)), 3.6))
    x = np.arange(len(stages))
    mean = [results[s]["bone_cv_limbs_pct"] for s in stages]
    top = [results[s]["bone_cv_max_pct"] for s in stages]
    ax.bar(x - 0.2, mean, 0.4, color=[colours.get(s) for s in stages], label="mean over limbs")
    ax.bar(x + 0.2, top, 0.4, color=[colours.get(s) for s in stages], alpha=0.45, hatch="//", label="max over limbs")
    ax.set_xticks(x, stages, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("bone length CV over frames (%)")
    ax.set_xlabel("stage")
    ax.set_title("Bone-length variation (upper arms, forearms, thighs, shins)", fontsize=11)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def reprojection_per_camera(results: dict[str, dict], path: Path, colours: dict[str, str]) -> Path | None:
    """Per group, median reprojection error per camera (px), one bar per stage."""
    stages = [s for s, r in results.items() if "per_camera" in r]
    if not stages:
        return None
    plt = _plt()
    cams = results[stages[0]]["per_camera"]["camera"]
    fig, axes = plt.subplots(
        len(GROUP_NAMES), 1, figsize=(max(8, 0.6 * len(cams) * max(1, len(stages)) / 2), 8), sharex=True
    )
    width = 0.8 / len(stages)
    x = np.arange(len(cams))
    for ax, g in zip(axes, GROUP_NAMES):
        for k, s in enumerate(stages):
            ax.bar(
                x - 0.4 + (k + 0.5) * width,
                results[s]["per_camera"][f"{g}_median_px"],
                width,
                label=s,
                color=colours.get(s),
            )
        ax.set_yscale("log")
        ax.set_ylabel("median px (log)")
        ax.set_title(f"{g}: reprojection error against the detections", fontsize=10)
        ax.grid(alpha=0.3, axis="y")
    axes[-1].set_xticks(x, cams, rotation=45, fontsize=8)
    axes[-1].set_xlabel("camera")
    axes[0].legend(fontsize=7, ncol=3)
    fig.suptitle("Reprojection error per camera", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def joint_uncertainty(results: dict[str, dict], path: Path, colours: dict[str, str]) -> Path | None:
    """Per group: the RMS per-axis std per frame (mm), its 1.96 band, and the RMS per-axis error where there is
    ground truth, for the stages that have a joint_uncertainty (`evaluate._joint_uncertainty`)."""
    stages = [s for s, r in results.items() if any(f"std_{g}_mm" in r["per_frame"] for g in GROUP_NAMES)]
    if not stages:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(GROUP_NAMES), 1, figsize=(9, 2.6 * len(GROUP_NAMES)), sharex=True, squeeze=False)
    axes = axes[:, 0]
    for ax, g in zip(axes, GROUP_NAMES):
        cover = []
        for stage in stages:
            r, c = results[stage], colours.get(stage)
            pf = r["per_frame"]
            if f"std_{g}_mm" not in pf:
                continue
            x, std = np.asarray(pf["frame"]), np.asarray(pf[f"std_{g}_mm"], float)
            ax.plot(x, std, color=c, lw=1.5, label=f"{stage}: std")
            ax.fill_between(x, 0, 1.96 * std, color=c, alpha=0.15, label=f"{stage}: 95 % half-width")
            if f"axis_err_{g}_mm" in pf:
                ax.plot(x, pf[f"axis_err_{g}_mm"], color=c, ls="--", marker=".", label=f"{stage}: error")
            if f"cover95_{g}" in r:
                cover.append(f"{stage} {100 * r[f'cover95_{g}']:.1f} % within 95 %")
        ax.set_ylabel("mm per axis")
        ax.set_ylim(bottom=0)
        ax.set_title(f"{g}" + (": " + ", ".join(cover) if cover else ""), fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("frame")
    fig.suptitle("Uncertainty of the fitted joints (RMS over the group's keypoints and axes)", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_figures(results: dict[str, dict], figures_dir: Path, stage_order: tuple[str, ...]) -> list[Path]:
    """Every figure the results support, under `figures_dir`; returns the written paths."""
    colours = _colours(results, stage_order)
    out = [
        errors_per_frame(results, figures_dir / "errors_per_frame.png", colours),
        acceleration_per_frame(results, figures_dir / "acceleration_per_frame.png", colours),
        bone_cv(results, figures_dir / "bone_cv.png", colours),
        reprojection_per_camera(results, figures_dir / "reprojection_per_camera.png", colours),
        joint_uncertainty(results, figures_dir / "joint_uncertainty.png", colours),
    ]
    return [p for p in out if p is not None]

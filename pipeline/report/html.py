"""`WORK/report/index.html`: the page a person looks at after `totalcapture evaluate` or the demo.

One self-contained folder (the page, `figures/`, `viewer/`; no network, opens from disk and from a static web
server). From the top:

- **the verdict**: is the capture good? The last stage's figures judged green / amber / red, the worst of them
  named, then the summary table: per stage (and per person), the figures that say it — failed frames, coverage,
  reprojection error, bone-length variation, jitter; keypoint and surface error, acceleration error and the
  uncertainty's calibration against ground truth where it exists — each judged by `THRESHOLDS` (listed in the page
  and in docs/report.md);
- the 3D viewer (`viewer.write_viewer`): every person's exported mesh in its colour, keypoints toggleable, a frame
  slider;
- the detailed tables (HTML tables with units in their headers, sortable by a click on a header), the figures with
  captions (`plots.FIGURES`), the cameras (per camera, its name and role, its reprojection error, its sheet of the
  fitted mesh over its images and the demo's full-size overlays), and the run (the latest run log and the store's
  status, as tables).

`write_html_report` writes it; `evaluate_index` is what `totalcapture evaluate` calls (camera sheets, then the page);
`overlays.write_index` (the demo's) writes the same page.
"""

from __future__ import annotations

import datetime as _dt
import html
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

GREEN, AMBER, RED = "green", "amber", "red"
MARK = {GREEN: "✓", AMBER: "~", RED: "✗"}
RANK = {GREEN: 0, AMBER: 1, RED: 2}
REFERENCE_FPS = 30.0
"""Jitter and acceleration thresholds are per frame² at this frame rate; at another rate the value is judged as
value × (fps / 30)² (the same acceleration in m/s²)."""
REFERENCE_HEIGHT_PX = 1080.0
"""Pixel thresholds are for images of this height; a figure from images H rows high is judged as value × 1080 / H
(the same angle in the image)."""


@dataclass(frozen=True)
class Threshold:
    """How one figure of the summary is judged: green when at least as good as `green`, amber when at least as
    good as `amber`, red otherwise (`higher` True: higher is better). `band`: the figure is a ratio judged by its
    distance from 1 (green within [1/green, green], amber within [1/amber, amber])."""

    key: str
    label: str
    unit: str
    green: float
    amber: float
    why: str
    higher: bool = False
    band: bool = False
    per_frame2: bool = False
    """A per-frame² figure (jitter, acceleration): judged at `REFERENCE_FPS`."""
    pixels: bool = False
    """A pixel figure (reprojection): judged at `REFERENCE_HEIGHT_PX`."""
    digits: int = 1
    short: str = ""
    """The summary table's header (default: `label`)."""

    def judge(self, value: float | None, fps: float = REFERENCE_FPS, image_height: float | None = None) -> str | None:
        """The colour of `value` at `fps` frames per second, from images `image_height` px high (None: judged as
        it is), or None for a missing value."""
        if value is None or not math.isfinite(value):
            return None
        if self.per_frame2:
            value = value * (fps / REFERENCE_FPS) ** 2
        if self.pixels and image_height is not None and image_height > 0:
            value = value * REFERENCE_HEIGHT_PX / image_height
        if self.band:
            if value <= 0:
                return RED
            value, higher = max(value, 1 / value), False
        else:
            higher = self.higher
        if (value >= self.green) if higher else (value <= self.green):
            return GREEN
        if (value >= self.amber) if higher else (value <= self.amber):
            return AMBER
        return RED

    def rule(self) -> str:
        """'green ≤ 8 px, amber ≤ 16 px, red above' (the page's and the docs' wording)."""
        u = f" {self.unit}" if self.unit not in ("", "%") else self.unit
        if self.band:
            return (
                f"green within {1 / self.green:.2f}–{self.green:g}, amber within {1 / self.amber:.2f}–"
                f"{self.amber:g}, red outside"
            )
        op, beyond = ("≥", "below") if self.higher else ("≤", "above")
        return f"green {op} {self.green:g}{u}, amber {op} {self.amber:g}{u}, red {beyond}"


THRESHOLDS: tuple[Threshold, ...] = (
    Threshold(
        "failed_pct",
        "failed frames",
        "%",
        1.0,
        5.0,
        "frames asked for that did not finish (failed, or skipped because an input failed); target < 1 %",
        short="failed",
    ),
    Threshold(
        "coverage_body_pct",
        "coverage, body",
        "%",
        95.0,
        80.0,
        "frames where at least half the body keypoints were found; target ≥ 95 %",
        higher=True,
        short="cover. body",
    ),
    Threshold(
        "coverage_hands_pct",
        "coverage, hands",
        "%",
        95.0,
        80.0,
        "frames where at least half the hand keypoints were found",
        higher=True,
        short="cover. hands",
    ),
    Threshold(
        "coverage_face_pct",
        "coverage, face",
        "%",
        95.0,
        80.0,
        "frames where at least half the face keypoints were found",
        higher=True,
        short="cover. face",
    ),
    Threshold(
        "reproj_body_px",
        "reprojection, body",
        "px",
        8.0,
        16.0,
        "median distance of the body keypoints projected into the fitting cameras from their 2D detections (a fit "
        "of the built-in detector's detections: its Adam's detection targets, the points it matched); target ≤ 8 px "
        "at 1080p, the figure judged × 1080 / the image height",
        pixels=True,
        short="reproj. body",
    ),
    Threshold(
        "reproj_hands_px",
        "reprojection, hands",
        "px",
        8.0,
        16.0,
        "the same for the hand keypoints",
        pixels=True,
        short="reproj. hands",
    ),
    Threshold(
        "reproj_face_px",
        "reprojection, face",
        "px",
        8.0,
        16.0,
        "the same for the face keypoints",
        pixels=True,
        short="reproj. face",
    ),
    Threshold(
        "bone_cv_limbs_pct",
        "bone-length variation",
        "%",
        2.0,
        5.0,
        "coefficient of variation over the frames of the upper arms', forearms', thighs' and shins' lengths, "
        "mean over the limbs: a person's bones do not change length",
        digits=2,
        short="bone CV",
    ),
    Threshold(
        "jitter_body_mm",
        "jitter, body",
        "mm/frame²",
        3.0,
        10.0,
        "mean absolute acceleration of the body keypoints (second differences of consecutive frames) at 30 fps: "
        "human motion stays below about 3 mm/frame² (3 m/s²); detection noise adds to it",
        per_frame2=True,
        short="jitter body",
    ),
    Threshold(
        "accel_body_mm",
        "acceleration error, body",
        "mm/frame²",
        1.0,
        3.0,
        "mean acceleration error of the body keypoints against the ground truth at 30 fps (the demo's final "
        "stage: 0.4)",
        per_frame2=True,
        short="accel. err. body",
    ),
    Threshold(
        "body_mm",
        "error, body",
        "mm",
        20.0,
        40.0,
        "mean 3D body keypoint error against the ground truth; target ≤ 20 mm",
        short="error body",
    ),
    Threshold(
        "hands_mm",
        "error, hands",
        "mm",
        10.0,
        20.0,
        "mean 3D hand keypoint error against the ground truth; target ≤ 10 mm",
        short="error hands",
    ),
    Threshold(
        "face_mm",
        "error, face",
        "mm",
        6.0,
        12.0,
        "mean 3D face keypoint error against the ground truth; target ≤ 6 mm",
        short="error face",
    ),
    Threshold(
        "surface_mm",
        "surface error",
        "mm",
        12.0,
        24.0,
        "mean distance between the fitted and the true surface, both ways, area-weighted; target ≤ 12 mm",
        short="surface error",
    ),
    Threshold(
        "silhouette_iou",
        "silhouette IoU",
        "",
        0.90,
        0.80,
        "overlap of the fitted mesh's silhouette with the true masks in the held-out cameras; target ≥ 0.90",
        higher=True,
        digits=3,
        short="silh. IoU",
    ),
    Threshold(
        "sigma_body_mm",
        "σ, body",
        "mm",
        20.0,
        40.0,
        "the uncertainty stage's expected 3D error of the triangulated body keypoints (median)",
        short="σ body",
    ),
    Threshold(
        "sigma_ratio_body",
        "error / σ, body",
        "",
        1.5,
        2.0,
        "RMS actual error / RMS predicted σ of the triangulated body keypoints against the ground truth: 1 = "
        "the uncertainty is right, above 1 it is too confident",
        band=True,
        digits=2,
        short="error/σ body",
    ),
    Threshold(
        "identity_switch_pct",
        "identity switches",
        "%",
        0.0,
        1.0,
        "frames in which a person slot holds another ground-truth person than the one it was matched to",
        short="identity switches",
    ),
)
"""The summary's figures and how each is judged (targets from docs/accuracy.md where the project has one)."""

THRESHOLD_BY_KEY = {t.key: t for t in THRESHOLDS}


# ------------------------------------------------------------------------------------------------ the figures
def summary_values(row: dict, iou: float | None = None) -> dict[str, float]:
    """The summary's figures of one evaluation row (a stage, or one person of it), in the units of `THRESHOLDS`."""
    out: dict[str, float] = {}
    frames, failed = row.get("frames"), row.get("failed_frames")
    if isinstance(frames, int) and isinstance(failed, int) and frames + failed > 0:
        out["failed_pct"] = 100.0 * failed / (frames + failed)
    for g in ("body", "hands", "face"):
        if f"coverage_{g}" in row:
            out[f"coverage_{g}_pct"] = 100.0 * row[f"coverage_{g}"]
    for key in (
        "reproj_body_px",
        "reproj_hands_px",
        "reproj_face_px",
        "bone_cv_limbs_pct",
        "jitter_body_mm",
        "accel_body_mm",
        "body_mm",
        "hands_mm",
        "face_mm",
        "sigma_body_mm",
        "sigma_ratio_body",
    ):
        if key in row:
            out[key] = row[key]
    surface = row.get("surface_area_mm", row.get("surface_mean_mm"))
    if surface is not None:
        out["surface_mm"] = surface
    if iou is not None:
        out["silhouette_iou"] = iou
    if "identity_switches" in row and frames:
        out["identity_switch_pct"] = 100.0 * row["identity_switches"] / frames
    return {k: float(v) for k, v in out.items() if isinstance(v, (int, float)) and v is not None}


def summary_rows(evaluation: dict[str, dict], iou: dict[str, float] | None = None) -> list[dict]:
    """Per stage (and per person of a multi-person stage), in the evaluation's order, the ground truth's own row
    left out: {"label", "stage", "slot", "fps", "values", "judged" {key: colour}}. `iou`: stage -> mean silhouette
    IoU of the held-out cameras."""
    rows = []
    for stage, r in evaluation.items():
        if stage == "gt":
            continue
        fps = float(r.get("fps") or REFERENCE_FPS)
        parts = [(stage, None, r)]
        if r.get("persons"):
            parts = []
            for p in r["persons"]:
                who = f"slot {p['slot']}" if p.get("slot") is not None else "no slot"
                if p.get("person") is not None:
                    who = f"person {p['person']}, {who}"
                parts.append((f"{stage} · {who}", p.get("slot"), {**p, "frames": p.get("frames", r.get("frames"))}))
        for label, slot, row in parts:
            values = summary_values(row, (iou or {}).get(stage))
            height = row.get("image_height_px", r.get("image_height_px"))
            judged = {k: THRESHOLD_BY_KEY[k].judge(v, fps, height) for k, v in values.items() if k in THRESHOLD_BY_KEY}
            rows.append(
                {
                    "label": label,
                    "stage": stage,
                    "slot": slot,
                    "fps": fps,
                    "image_height_px": height,
                    "values": values,
                    "judged": {k: c for k, c in judged.items() if c is not None},
                }
            )
    return rows


def worst(judged: dict[str, str]) -> str | None:
    return max(judged.values(), key=RANK.__getitem__) if judged else None


def verdict(rows: list[dict], stage_order: tuple[str, ...]) -> dict | None:
    """The capture's verdict: the last stage of `stage_order` present among `rows` (all its persons), its worst
    judgement, and its figures that are not green (worst first)."""
    present = [s for s in stage_order if any(r["stage"] == s for r in rows)]
    if not present:
        return None
    stage = present[-1]
    mine = [r for r in rows if r["stage"] == stage]
    problems = []
    for r in mine:
        for key, colour in r["judged"].items():
            if colour != GREEN:
                problems.append((RANK[colour], r, key, colour))
    problems.sort(key=lambda p: -p[0])
    colours = [c for r in mine for c in r["judged"].values()]
    return {
        "stage": stage,
        "colour": max(colours, key=RANK.__getitem__) if colours else None,
        "rows": mine,
        "problems": [(r, key, colour) for _, r, key, colour in problems],
        "counts": {c: colours.count(c) for c in (GREEN, AMBER, RED)},
    }


# ------------------------------------------------------------------------------------------------ HTML pieces
def _fmt(value, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}".replace(",", " ")
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.{digits}f}"
    return str(value)


def _cell(value, digits: int = 2, colour: str | None = None, title: str = "") -> str:
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    v = float(value) if number and math.isfinite(float(value)) else ""
    cls = ["n"] if number or value is None else []
    if colour:
        cls.append(colour)
    mark = f"<span class='mark'>{MARK[colour]}</span> " if colour else ""
    t = f" title='{html.escape(title, quote=True)}'" if title else ""
    return f"<td class='{' '.join(cls)}' data-v='{v}'{t}>{mark}{html.escape(_fmt(value, digits))}</td>"


def table(head: list[str], rows: list[list[str]], caption: str = "", sortable: bool = True, cls: str = "") -> str:
    """An HTML table (cells already rendered as `<td>`/`<th>`), in a horizontally scrolling box so that no line
    is wider than the page."""
    th = "".join(f"<th scope='col'>{h}</th>" for h in head)
    body = "\n".join(f"<tr>{''.join(r)}</tr>" for r in rows)
    classes = " ".join(c for c in ("sortable" if sortable else "", cls) if c)
    cap = f"<caption>{caption}</caption>" if caption else ""
    return (
        f"<div class='scroll'><table class='{classes}'>{cap}<thead><tr>{th}</tr></thead>"
        f"<tbody>\n{body}\n</tbody></table></div>"
    )


def _label_cell(text: str, slot: int | None = None) -> str:
    swatch = ""
    if slot is not None:
        from totalcapture.tasks.viz.overlay import PERSON_PALETTE

        swatch = f"<span class='swatch' style='background:rgb{tuple(PERSON_PALETTE[int(slot) % len(PERSON_PALETTE)])}'></span>"
    return f"<th scope='row'>{swatch}{html.escape(text)}</th>"


def summary_table(rows: list[dict]) -> str:
    keys = [t.key for t in THRESHOLDS if any(t.key in r["values"] for r in rows)]
    head = ["stage"] + [summary_header(THRESHOLD_BY_KEY[k]) for k in keys]
    body = []
    for r in rows:
        w = worst(r["judged"])
        mark = f" <span class='{w}' title='worst figure: {w}'>{MARK[w]}</span>" if w else ""
        cells = [_label_cell(r["label"], r["slot"])[:-5] + mark + "</th>"]
        for k in keys:
            t = THRESHOLD_BY_KEY[k]
            cells.append(_cell(r["values"].get(k), t.digits, r["judged"].get(k), f"{t.label}: {t.rule()}"))
        body.append(cells)
    return table(head, body, cls="summary")


def unit_name(t: Threshold) -> str:
    return t.unit or ("ratio" if t.band else "fraction")


def summary_header(t: Threshold) -> str:
    """'reproj. body (px)': the short label with the unit ('ratio' for a band)."""
    unit = t.unit or ("ratio" if t.band else "")
    return f"{t.short or t.label}{f' ({unit})' if unit else ''}"


def thresholds_table() -> str:
    body = [
        [
            f"<th scope='row'>{html.escape(t.label)}</th>",
            f"<td class='unit'>{html.escape(unit_name(t))}</td>",
            f"<td>{html.escape(t.rule())}</td>",
            f"<td class='text'>{html.escape(t.why)}</td>",
        ]
        for t in THRESHOLDS
    ]
    return table(["figure", "unit", "judgement", "what it is"], body, sortable=False, cls="thresholds")


COLUMN_GROUPS: tuple[tuple[str, str, tuple[tuple[str, str, float, int], ...]], ...] = (
    (
        "Keypoints against the ground truth",
        "Mean 3D distance of each group's keypoints from the ground truth, the share of ground-truth keypoints found, "
        "and identity switches (several people).",
        (
            ("body_mm", "body (mm)", 1, 2),
            ("hands_mm", "hands (mm)", 1, 2),
            ("face_mm", "face (mm)", 1, 2),
            ("body_found", "body found (%)", 100, 1),
            ("hands_found", "hands found (%)", 100, 1),
            ("face_found", "face found (%)", 100, 1),
            ("identity_switches", "identity switches (frames)", 1, 0),
        ),
    ),
    (
        "Surface against the ground truth",
        "Distances between the fitted and the true surface (mean of both directions; area-weighted samples unless "
        "'per vertex'; p90: 90th percentile).",
        (
            ("surface_area_mm", "surface, area-weighted (mm)", 1, 2),
            ("surface_body_mm", "surface, body (mm)", 1, 2),
            ("surface_hands_mm", "surface, hands (mm)", 1, 2),
            ("surface_face_mm", "surface, face (mm)", 1, 2),
            ("surface_mean_mm", "surface, per vertex (mm)", 1, 2),
            ("gt_to_fit_mean_mm", "true → fit, mean (mm)", 1, 2),
            ("gt_to_fit_p90_mm", "true → fit, p90 (mm)", 1, 2),
            ("fit_to_gt_mean_mm", "fit → true, mean (mm)", 1, 2),
            ("fit_to_gt_p90_mm", "fit → true, p90 (mm)", 1, 2),
        ),
    ),
    (
        "Motion and skeleton",
        "Acceleration error against the ground truth and jitter (mean |acceleration|) per group, and how much the "
        "limbs' bone lengths vary over the frames. The ground truth's own row is the floor a smooth capture reaches.",
        (
            ("accel_body_mm", "accel. error, body (mm/frame²)", 1, 2),
            ("accel_hands_mm", "accel. error, hands (mm/frame²)", 1, 2),
            ("accel_face_mm", "accel. error, face (mm/frame²)", 1, 2),
            ("jitter_body_mm", "jitter, body (mm/frame²)", 1, 2),
            ("jitter_hands_mm", "jitter, hands (mm/frame²)", 1, 2),
            ("jitter_face_mm", "jitter, face (mm/frame²)", 1, 2),
            ("bone_cv_limbs_pct", "bone CV, limbs mean (%)", 1, 2),
            ("bone_cv_max_pct", "bone CV, limbs max (%)", 1, 2),
        ),
    ),
    (
        "Against the detections",
        "Reprojection error of the keypoints against the fitting cameras' 2D detections (median and mean over "
        "cameras, frames and keypoints) and coverage (frames with each group found; unfinished frames count as not "
        "found).",
        (
            ("reproj_body_px", "reproj. body, median (px)", 1, 2),
            ("reproj_hands_px", "reproj. hands, median (px)", 1, 2),
            ("reproj_face_px", "reproj. face, median (px)", 1, 2),
            ("reproj_body_mean_px", "reproj. body, mean (px)", 1, 2),
            ("reproj_hands_mean_px", "reproj. hands, mean (px)", 1, 2),
            ("reproj_face_mean_px", "reproj. face, mean (px)", 1, 2),
            ("coverage_body", "coverage, body (%)", 100, 1),
            ("coverage_hands", "coverage, hands (%)", 100, 1),
            ("coverage_face", "coverage, face (%)", 100, 1),
            ("coverage_limbs", "coverage, limbs (%)", 100, 1),
            ("failed_frames", "unfinished frames", 1, 0),
        ),
    ),
    (
        "What each stage changed",
        "Frames in which the stage lowered (better) or raised (worse) a group's median reprojection error against the "
        "detections by more than 0.05 px, compared with the stage before it over the frames both finished: without "
        "ground truth, the stages that did work (a fit stage with neither a cloud nor silhouettes repeats its input; "
        "a failed pass improves nothing).",
        (
            ("compared_frames", "frames compared", 1, 0),
            ("improved_body", "better, body", 1, 0),
            ("worse_body", "worse, body", 1, 0),
            ("improved_hands", "better, hands", 1, 0),
            ("worse_hands", "worse, hands", 1, 0),
            ("improved_face", "better, face", 1, 0),
            ("worse_face", "worse, face", 1, 0),
        ),
    ),
    (
        "Uncertainty of the triangulation",
        "The uncertainty stage's expected 3D error per group (median σ) and, with ground truth, RMS actual error / RMS "
        "σ (1 = the uncertainty is right; above 1 it is too confident).",
        (
            ("sigma_body_mm", "σ, body (mm)", 1, 2),
            ("sigma_hands_mm", "σ, hands (mm)", 1, 2),
            ("sigma_face_mm", "σ, face (mm)", 1, 2),
            ("sigma_ratio_body", "error/σ, body (ratio)", 1, 2),
            ("sigma_ratio_hands", "error/σ, hands (ratio)", 1, 2),
            ("sigma_ratio_face", "error/σ, face (ratio)", 1, 2),
        ),
    ),
    (
        "Uncertainty of the fitted joints",
        "The joint_uncertainty stage's per-axis standard deviation of the final fit's keypoints per group (median) and, "
        "with ground truth, how often the error along an axis lies within the 95 % interval (±1.96 std): about 95 % "
        "when the uncertainty is right, fewer when it is too confident.",
        (
            ("std_body_mm", "std, body (mm)", 1, 2),
            ("std_hands_mm", "std, hands (mm)", 1, 2),
            ("std_face_mm", "std, face (mm)", 1, 2),
            ("cover95_body", "within 95 %, body (%)", 100, 1),
            ("cover95_hands", "within 95 %, hands (%)", 100, 1),
            ("cover95_face", "within 95 %, face (%)", 100, 1),
        ),
    ),
)
"""The detailed tables: (title, caption, ((evaluation key, header with unit, scale, decimals), ...))."""


def detail_tables(evaluation: dict[str, dict]) -> str:
    from totalcapture.pipeline.report.evaluate_people import expand_rows, identity_lines

    rows = expand_rows(evaluation)
    parts = []
    for title, caption, columns in COLUMN_GROUPS:
        cols = [c for c in columns if any(c[0] in r for r in rows.values())]
        have = {name: r for name, r in rows.items() if any(c[0] in r for c in cols)}
        if not cols or not have:
            continue
        body = []
        for name, r in have.items():
            label = "ground truth" if name == "gt" else name
            cells = [_label_cell(label, r.get("slot")), _cell(r.get("frames"), 0)]
            for key, _, scale, digits in cols:
                v = r.get(key)
                cells.append(_cell(v * scale if isinstance(v, (int, float)) and scale != 1 else v, digits))
            body.append(cells)
        parts.append(
            f"<h3>{html.escape(title)}</h3>"
            + table(["stage", "frames"] + [html.escape(h) for _, h, _, _ in cols], body, caption=html.escape(caption))
        )
    ids = identity_lines(evaluation)
    if ids:
        parts.append("<h3>Identities</h3><ul>" + "".join(f"<li>{html.escape(x)}</li>" for x in ids) + "</ul>")
    return "\n".join(parts)


def figures_section(report_dir: Path) -> str:
    from totalcapture.pipeline.report.plots import FIGURES

    items = []
    for name, caption in FIGURES:
        if (report_dir / "figures" / name).is_file():
            items.append(
                f"<figure><img src='figures/{name}' alt='{html.escape(caption, quote=True)}'>"
                f"<figcaption>{html.escape(caption)}</figcaption></figure>"
            )
    return "<section id='figures'><h2>Figures</h2>" + "\n".join(items) + "</section>" if items else ""


def cameras_section(
    report_dir: Path, evaluation: dict | None, overlays: dict, sheets: dict | None, stage_order: tuple[str, ...]
) -> str:
    """Per camera: its name and role, its median reprojection error (the last stage with detections), its
    silhouette IoU, its sheet of the fitted mesh over its images and the demo's full-size overlay."""
    cams: dict[str, dict] = {}
    for s in (sheets or {}).get("sheets", []):
        cams.setdefault(s["camera"], {"role": s["role"]})["sheet"] = s
    for path, cam in zip(overlays.get("images", []), overlays.get("cameras", [])):
        cams.setdefault(cam, {"role": None}).setdefault("overlays", []).append(path)
    reproj: dict[str, dict[str, float]] = {}
    heights: dict[str, float | None] = {}
    reproj_stage = None
    for stage in reversed([s for s in stage_order if s in (evaluation or {})]):
        pc = evaluation[stage].get("per_camera")
        if pc:
            reproj_stage = stage
            for i, cam in enumerate(pc["camera"]):
                reproj[cam] = {g: pc[f"{g}_median_px"][i] for g in ("body", "hands", "face")}
                heights[cam] = pc["image_height_px"][i] if "image_height_px" in pc else None
                cams.setdefault(cam, {"role": "fit"})
            break
    if not cams:
        return ""
    iou = overlays.get("silhouette_iou", {})
    order = sorted(cams, key=lambda c: ({"fit": 0, "eval": 1}.get(cams[c].get("role"), 2), c))
    parts = ["<section id='cameras'><h2>Cameras</h2>"]
    if sheets and sheets.get("sheets"):
        parts.append(
            f"<p class='caption'>Per camera: the fitted mesh of {html.escape(sheets['stage'])} shaded over "
            f"frames {', '.join(map(str, sheets['frames']))} of its images (listed in "
            f"<a href='camera_sheets.json'>camera_sheets.json</a>).</p>"
        )
    t_rep, t_iou = THRESHOLD_BY_KEY["reproj_body_px"], THRESHOLD_BY_KEY["silhouette_iou"]
    for cam in order:
        c = cams[cam]
        role = {"fit": "fitting camera", "eval": "held-out camera"}.get(c.get("role"), "camera")
        facts = []
        if cam in reproj:
            vals = ", ".join(f"{g} {_fmt(v)} px" for g, v in reproj[cam].items() if v is not None and math.isfinite(v))
            colour = t_rep.judge(reproj[cam].get("body"), image_height=heights.get(cam))
            mark = f"<span class='{colour}'>{MARK[colour]}</span> " if colour else ""
            facts.append(f"{mark}median reprojection error of {html.escape(reproj_stage)}: {vals or '–'}")
        if cam in iou:
            colour = t_iou.judge(iou[cam])
            facts.append(f"<span class='{colour}'>{MARK[colour]}</span> silhouette IoU {iou[cam]:.3f}")
        parts.append(f"<section class='camera'><h3>Camera {html.escape(cam)} <span class='role'>{role}</span></h3>")
        if facts:
            parts.append("<p>" + "; ".join(facts) + "</p>")
        if "sheet" in c:
            s = c["sheet"]
            parts.append(
                f"<figure><img src='{html.escape(s['path'], quote=True)}' alt='camera {html.escape(cam)}'>"
                f"<figcaption>Camera {html.escape(cam)}: the fitted mesh over frames "
                f"{', '.join(map(str, s['frames']))}.</figcaption></figure>"
            )
        for p in c.get("overlays", []):
            name = Path(p).name
            parts.append(
                f"<figure><img src='figures/{html.escape(name, quote=True)}' alt='overlay {html.escape(cam)}'>"
                f"<figcaption>Camera {html.escape(cam)} at full size: the fitted mesh of "
                f"{html.escape(overlays.get('stage', ''))}, frame {overlays.get('frame')}, over the image"
                f"{' (the true silhouette outlined)' if cam in iou else ''}.</figcaption></figure>"
            )
        parts.append("</section>")
    skipped = (sheets or {}).get("skipped") or {}
    if skipped:
        items = "".join(f"<li>{html.escape(c)}: {html.escape(why)}</li>" for c, why in skipped.items())
        parts.append(f"<p>Cameras without a readable image (no sheet):</p><ul>{items}</ul>")
    parts.append("</section>")
    return "\n".join(parts)


def run_section(work: Path | None, summary_text: str | None) -> str:
    """The latest run (WORK/runs/run_*.json) and the store's stage instances, as tables."""
    parts = ["<section id='run'><h2>Run</h2>"]
    from totalcapture.pipeline.engine.runner import latest_run_log

    payload, name = latest_run_log(work)
    if payload is not None:
        stages = list(payload.get("keys", {}))
        fails = {}
        for r in payload.get("failed", []) + payload.get("skipped", []):
            fails.setdefault(r["stage"], []).append(r)
        body = []
        for s in stages:
            body.append(
                [
                    _label_cell(s),
                    _cell(payload.get("cached", {}).get(s, 0), 0),
                    _cell(payload.get("computed", {}).get(s, 0), 0),
                    _cell(sum(1 for r in payload.get("failed", []) if r["stage"] == s), 0),
                    _cell(sum(1 for r in payload.get("skipped", []) if r["stage"] == s), 0),
                    _cell(payload.get("task_seconds", {}).get(s), 2),
                    f"<td><code>{html.escape(str(payload['keys'][s]))}</code></td>",
                ]
            )
        parts.append(
            f"<p>The latest run ({html.escape(name)}): wall time {_fmt(payload.get('seconds'), 1)} s, "
            f"scheduler {html.escape(str(payload.get('scheduler', '?')))}.</p>"
        )
        parts.append(
            table(
                [
                    "stage",
                    "cached (frames)",
                    "computed (frames)",
                    "failed (frames)",
                    "skipped (frames)",
                    "task time (s)",
                    "instance key",
                ],
                body,
            )
        )
        metrics = payload.get("metrics") or {}
        mrows = [
            [
                _label_cell(stage),
                "<td class='text'>"
                + " · ".join(
                    f"{html.escape(k)} <b>{html.escape(_fmt(v, 4 if isinstance(v, float) else 0))}</b>"
                    for k, v in m.items()
                )
                + "</td>",
            ]
            for stage, m in metrics.items()
        ]
        if mrows:
            parts.append(
                "<h3>Stage figures of the run</h3>"
                + table(["stage", "figures (the stage's own summary)"], mrows, sortable=False)
            )
        people = people_section(payload.get("people") or {})
        if people:
            parts.append(people)
        failed = payload.get("failed", [])
        if failed:
            frows = [
                [
                    _label_cell(r["stage"]),
                    _cell(r.get("frame"), 0),
                    f"<td class='text'>{html.escape(str(r.get('error', '')).splitlines()[0][:300])}</td>",
                ]
                for r in failed[:50]
            ]
            parts.append(f"<h3>Failed frames ({len(failed)})</h3>" + table(["stage", "frame", "error"], frows))
    status = _status_rows(work)
    if status:
        parts.append(
            "<h3>The store</h3>"
            + table(["stage", "sequence", "instance key", "frames", "done", "failed", "missing", "last run"], status)
        )
    if summary_text:
        parts.append(
            f"<details><summary>as printed by the command</summary><pre>{html.escape(summary_text)}</pre></details>"
        )
    if len(parts) == 1:
        return ""
    parts.append("</section>")
    return "\n".join(parts)


def people_section(people: dict[str, dict]) -> str:
    """The run's people per sequence (the run log's "people", `stages.people_count.people_report`): participants
    fitted, bystanders reported and not fitted (with the most views each had), participants left out beyond the
    maximum, person-frames left out for too few views; "" when the run counted no one (a single-person run)."""
    if not people:
        return ""
    rows = []
    for name, r in people.items():
        by = r.get("bystanders")
        by_views = ", ".join(str(v) for v in r.get("bystander_max_views", []))
        rows.append(
            [
                _label_cell(name),
                _cell(r.get("participants"), 0),
                _cell(by, 0, AMBER if by else None, f"seen by at most {by_views} views" if by else ""),
                f"<td class='text'>{html.escape(by_views) if by_views else '–'}</td>",
                _cell(r.get("left_out_over_max_people"), 0),
                _cell(r.get("person_frames_few_views"), 0),
                _cell(r.get("fit_min_views"), 0),
            ]
        )
    notes = "".join(f"<li>{html.escape(r['description'])}</li>" for r in people.values() if r.get("description"))
    return (
        "<h3>People</h3><p>Bystanders are people tracked in enough frames but never seen by "
        "<code>ingest.people.min_views</code> views: they are reported here, not fitted.</p>"
        + table(
            [
                "sequence",
                "participants (fitted)",
                "bystanders (reported, not fitted)",
                "bystanders' most views",
                "left out (beyond the maximum)",
                "person-frames with too few views",
                "fit_min_views",
            ],
            rows,
            sortable=False,
        )
        + (f"<ul>{notes}</ul>" if notes else "")
    )


def _status_rows(work: Path | None) -> list[list[str]]:
    from totalcapture.pipeline.engine.errors import StoreError
    from totalcapture.pipeline.engine.graph import frames_status
    from totalcapture.pipeline.engine.runner import store_location
    from totalcapture.pipeline.engine.store import ArtifactStore

    if work is None or not (work / "store.zarr" / "zarr.json").is_file():
        return []
    try:
        store = ArtifactStore(store_location(str(work)), create=False)
        rows = []
        for inst in store.instances():
            st = frames_status(inst)
            attrs = inst.attrs
            seq = attrs.get("sequence_name") or ("(dataset)" if isinstance(attrs.get("sequence"), list) else "–")
            rows.append(
                [
                    _label_cell(inst.stage),
                    f"<td>{html.escape(str(seq))}</td>",
                    f"<td><code>{html.escape(inst.key)}</code></td>",
                    _cell("reduction" if inst.is_reduction else len(inst.frames), 0),
                    _cell(st["done"], 0),
                    _cell(st["failed"], 0, RED if st["failed"] else None),
                    _cell(st["missing"], 0),
                    f"<td>{html.escape(str(attrs.get('last_run', '–')))}</td>",
                ]
            )
        return rows
    except StoreError as exc:
        log.warning("%s: the store's status is not in the report (%s)", work, exc)
        return []


# ------------------------------------------------------------------------------------------------ the viewer
def viewer_section(
    report_dir: Path, work: Path | None, stage: str | None, glb: Path | None = None, sequence: str | None = None
) -> str:
    """The 3D viewer of `stage`: its exported .glb files (WORK/results/[<sequence>/]<stage>/<stage>.glb, or one per
    person under person_<k>/; or `glb`) in the persons' colours, and its keypoints from the store."""
    from totalcapture.pipeline.report.viewer import ViewerModel, write_viewer
    from totalcapture.tasks.viz.overlay import PERSON_PALETTE

    models: list[ViewerModel] = []
    if glb is not None:
        models = [ViewerModel(Path(glb), PERSON_PALETTE[0], "person")]
    elif stage and work is not None:
        results = work / "results" / (f"{sequence}/{stage}" if sequence else stage)
        one = results / f"{stage}.glb"
        if one.is_file():
            models = [ViewerModel(one, PERSON_PALETTE[0], "person")]
        else:
            for p in sorted(results.glob(f"person_*/{stage}.glb")):
                k = int(p.parent.name.split("_")[-1]) if p.parent.name.split("_")[-1].isdigit() else len(models)
                models.append(ViewerModel(p, PERSON_PALETTE[k % len(PERSON_PALETTE)], f"person slot {k}"))
    keypoints = _viewer_keypoints(work, stage, sequence) if stage else None
    if keypoints is not None and len(models) > 1:
        keypoints = _with_labels(keypoints, [f"person slot {k}" for k in _slots(keypoints)])
    section = write_viewer(report_dir, models=models, keypoints=keypoints)
    if not section and stage:
        section = (
            f"<section id='viewer'><h2>3D viewer</h2><p>No exported mesh of {html.escape(stage)}: "
            f"<code>totalcapture export WORK --stage {html.escape(stage)} --format glb</code>, then write the "
            "report again.</p></section>"
        )
    return section


def _slots(kp) -> list[int]:
    return [
        int(label.rsplit(" ", 1)[-1]) if label.rsplit(" ", 1)[-1].isdigit() else k for k, label in enumerate(kp.labels)
    ]


def _with_labels(kp, labels: list[str]):
    from dataclasses import replace

    return replace(kp, labels=tuple(labels))


def _viewer_keypoints(work: Path | None, stage: str, sequence: str | None):
    """The stage's keypoints of its finished frames (every person slot holding someone), or None without a store."""
    from totalcapture.pipeline.engine.errors import StoreError
    from totalcapture.pipeline.engine.runner import ArtifactStore, latest_instance, store_location
    from totalcapture.pipeline.engine.store import DONE
    from totalcapture.pipeline.report.viewer import ViewerKeypoints
    from totalcapture.pipeline.stages import KEYPOINT_STAGES
    from totalcapture.tasks.capture.metrics import bone_index
    from totalcapture.tasks.viz.overlay import PERSON_PALETTE

    if work is None or stage not in KEYPOINT_STAGES or not (work / "store.zarr" / "zarr.json").is_file():
        return None
    try:
        store = ArtifactStore(store_location(str(work)), create=False)
        if not store.instances(stage):
            return None
        inst = latest_instance(store, stage, None, sequence)
        done = np.flatnonzero(inst.status() == DONE)
        if not done.size:
            return None
        kp = inst.read_all(KEYPOINT_STAGES[stage])[done][..., :3].astype(np.float32)  # (F, person, 137, 3)
    except StoreError as exc:
        if type(exc).__name__ == "CorruptChunkError":
            raise  # recomputed by `recovering`, or reported
        log.warning("%s: no keypoints in the viewer (%s)", work, exc)
        return None
    slots = [k for k in range(kp.shape[1]) if np.isfinite(kp[:, k]).any()]
    if not slots:
        return None
    fps = 30.0
    labels = tuple("person" if len(slots) == 1 else f"person slot {k}" for k in slots)
    colors = tuple(tuple(PERSON_PALETTE[k % len(PERSON_PALETTE)]) for k in slots)
    return ViewerKeypoints(np.asarray(inst.frames)[done], kp[:, slots], colors, labels, bone_index(), fps)


# ------------------------------------------------------------------------------------------------ the page
STYLE = """
:root { --green: #1a7f37; --green-bg: #dafbe1; --amber: #8a5a00; --amber-bg: #fff1c2; --red: #b42318;
        --red-bg: #ffe4e0; --line: #d0d7de; --muted: #57606a; }
* { box-sizing: border-box; }
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; color: #1f2328; background: #fff;
       max-width: 1320px; margin: 0 auto; padding: 12px 16px 40px; overflow-wrap: anywhere; }
h1 { font-size: 24px; margin: 8px 0 2px; } h2 { font-size: 19px; margin: 28px 0 8px; border-bottom: 1px solid var(--line); }
h3 { font-size: 16px; margin: 18px 0 6px; } .sub, .caption, caption, figcaption, .role { color: var(--muted); }
.role { font-size: 13px; font-weight: normal; }
.scroll { max-width: 100%; overflow-x: auto; }
table { border-collapse: collapse; font-size: 13px; margin: 4px 0 10px; }
caption { caption-side: top; text-align: left; font-size: 13px; padding-bottom: 4px; }
th, td { border: 1px solid var(--line); padding: 3px 7px; vertical-align: top; }
thead th { background: #eaeef2; text-align: left; white-space: normal; overflow-wrap: normal; word-break: normal;
           hyphens: manual; min-width: 4.5em; }
table.summary { font-size: 12.5px; } table.summary thead th { min-width: 4.6em; font-size: 12px; }
table.summary th, table.summary td { padding: 3px 4px; }
table.sortable thead th { cursor: pointer; } table.sortable thead th:hover { background: #dde3ea; }
tbody th { text-align: left; font-weight: 600; white-space: nowrap; }
td.n { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.text { white-space: normal; } td.unit { white-space: nowrap; }
td.green, span.green { color: var(--green); } td.green { background: var(--green-bg); }
td.amber, span.amber { color: var(--amber); } td.amber { background: var(--amber-bg); }
td.red, span.red { color: var(--red); } td.red { background: var(--red-bg); }
.mark { font-weight: bold; }
.verdict { border: 2px solid var(--line); border-radius: 6px; padding: 10px 14px; margin: 10px 0; }
.verdict.green { border-color: var(--green); background: var(--green-bg); }
.verdict.amber { border-color: var(--amber); background: var(--amber-bg); }
.verdict.red { border-color: var(--red); background: var(--red-bg); }
.verdict strong { font-size: 17px; } .verdict ul { margin: 4px 0 0; }
.swatch { display: inline-block; width: 11px; height: 11px; border-radius: 2px; margin-right: 5px;
          vertical-align: baseline; }
.person { margin-right: 14px; }
figure { margin: 10px 0 18px; } figure img, .camera img { max-width: 100%; height: auto; border: 1px solid var(--line); }
figcaption { font-size: 13px; margin-top: 3px; }
#tc-viewer { max-width: 100%; overflow: hidden; }
.controls { margin: 6px 0; display: flex; flex-wrap: wrap; gap: 8px; align-items: center; }
pre { white-space: pre-wrap; overflow-wrap: anywhere; font-size: 12px; background: #f6f8fa; padding: 8px; }
code { font-size: 90%; }
nav a { margin-right: 12px; }
"""

SCRIPT_HEAD = """<script>
document.documentElement.dataset.errors = "0";
window.TC_ERRORS = [];
function tcError(text) { window.TC_ERRORS.push(String(text)); document.documentElement.dataset.errors = String(window.TC_ERRORS.length); }
window.addEventListener("error", function (e) { tcError(e.message || e); });
window.addEventListener("unhandledrejection", function (e) { tcError(e.reason); });
</script>"""
"""First in the page: errors of any later script are counted in <html data-errors> (the tests read it)."""

SCRIPT_SORT = """<script>
(function () {
  function value(td) { var v = td.getAttribute("data-v"); return v === null || v === "" ? null : parseFloat(v); }
  document.querySelectorAll("table.sortable").forEach(function (table) {
    table.querySelectorAll("thead th").forEach(function (th, col) {
      th.title = "sort by this column";
      th.addEventListener("click", function () {
        var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
        var dir = th.dataset.dir === "asc" ? -1 : 1; th.dataset.dir = dir > 0 ? "asc" : "desc";
        rows.sort(function (a, b) {
          var x = a.cells[col], y = b.cells[col], vx = value(x), vy = value(y);
          if (vx !== null || vy !== null) {
            if (vx === null) return 1; if (vy === null) return -1; return dir * (vx - vy);
          }
          return dir * x.textContent.localeCompare(y.textContent);
        });
        rows.forEach(function (r) { body.appendChild(r); });
      });
    });
  });
})();
</script>"""


def write_html_report(
    report_dir: str | Path,
    evaluation: dict | None = None,
    *,
    work: str | Path | None = None,
    overlays: dict | None = None,
    sheets: dict | None = None,
    glb: str | Path | None = None,
    summary_text: str | None = None,
    sequence: str | None = None,
) -> Path:
    """Write REPORT/index.html (module docstring) and its viewer files; returns the page's path.

    evaluation: `evaluate.evaluate`'s results (None: no accuracy sections); work: the work directory (its store
    gives the viewer's keypoints and the status tables, its runs/ the run table; default: REPORT's parent);
    overlays: `overlays.write_overlays`' result; sheets: `camera_sheets.write_camera_sheets`' result; glb: the
    model to show (default: the exported glb of the overlays' or sheets' stage, else of the last fitted stage in the
    store); summary_text: the run summary as the command printed it (shown folded). A damaged chunk the page reads
    is recomputed from its inputs or reported (`runner.recovering`)."""
    from totalcapture.pipeline.engine.runner import recovering

    return recovering(
        _write_html_report,
        Path(report_dir),
        evaluation,
        None if work is None else Path(work),
        overlays or {},
        sheets,
        glb,
        summary_text,
        sequence,
    )


def _write_html_report(
    report_dir: Path,
    evaluation: dict | None,
    work: Path | None,
    overlays: dict,
    sheets: dict | None,
    glb,
    summary_text: str | None,
    sequence: str | None,
) -> Path:
    from totalcapture.pipeline.report.evaluate import STAGE_ORDER

    report_dir.mkdir(parents=True, exist_ok=True)
    work = work if work is not None else report_dir.parent
    stage = overlays.get("stage") or (sheets or {}).get("stage")
    if stage is None and (work / "store.zarr" / "zarr.json").is_file():
        from totalcapture.pipeline.report.camera_sheets import mesh_stage

        stage = mesh_stage(str(work), STAGE_ORDER, sequence)
    viewer_stage = stage or next((s for s in reversed(STAGE_ORDER) if evaluation and s in evaluation), None)
    iou = overlays.get("silhouette_iou") or {}
    stage_iou = {overlays["stage"]: float(np.mean(list(iou.values())))} if iou and overlays.get("stage") else {}
    rows = summary_rows(evaluation or {}, stage_iou)
    v = verdict(rows, STAGE_ORDER)
    written = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M")
    seq_name = sequence or _sequence_of(work) or Path(str((sheets or {}).get("sequence") or "")).name or None
    body = [
        f"<h1>totalcapture report</h1><p class='sub'>{html.escape(str(seq_name or ''))}"
        f"{' · ' if seq_name else ''}work directory <code>{html.escape(str(work))}</code> · written {written}</p>",
        "<nav><a href='#summary'>summary</a><a href='#viewer'>3D viewer</a><a href='#tables'>tables</a>"
        "<a href='#figures'>figures</a><a href='#cameras'>cameras</a><a href='#run'>run</a>"
        "<a href='#thresholds'>how figures are judged</a></nav>",
    ]
    body.append(_summary_html(rows, v))
    body.append(viewer_section(report_dir, work, viewer_stage, Path(glb) if glb else None, sequence))
    if evaluation:
        body.append(
            f"<section id='tables'><h2>Accuracy tables</h2>{detail_tables(evaluation)}"
            "<p class='caption'>Click a column's header to sort by it. The same figures are in "
            "<a href='evaluation.json'>evaluation.json</a>.</p></section>"
        )
    body.append(figures_section(report_dir))
    body.append(cameras_section(report_dir, evaluation, overlays, sheets, STAGE_ORDER))
    body.append(run_section(work, summary_text))
    body.append(
        "<section id='thresholds'><h2>How the figures are judged</h2><p class='caption'>Each figure of the "
        "summary is green, amber or red by these rules (targets of the project where it has one: "
        "docs/accuracy.md; the rules are in docs/report.md). Jitter and acceleration are judged at 30 fps: "
        "at another frame rate a value counts as value × (fps / 30)².</p>"
        f"{thresholds_table()}</section>"
    )
    page = [
        "<!DOCTYPE html>",
        "<html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>totalcapture report{' · ' + html.escape(str(seq_name)) if seq_name else ''}</title>",
        SCRIPT_HEAD,
        f"<style>{STYLE}</style></head><body>",
        *[b for b in body if b],
        SCRIPT_SORT,
        "</body></html>",
    ]
    path = report_dir / "index.html"
    path.write_text("\n".join(page), encoding="utf-8")
    return path


def _summary_html(rows: list[dict], v: dict | None) -> str:
    parts = ["<section id='summary'><h2>Is the capture good?</h2>"]
    if v is None:
        parts.append(
            "<p>No evaluation: run <code>totalcapture evaluate WORK</code> for the figures and their "
            "judgement.</p></section>"
        )
        return "\n".join(parts)
    colour = v["colour"]
    head = {GREEN: "Good", AMBER: "Usable, with care", RED: "Not good yet", None: "Not judged"}[colour]
    counts = ", ".join(f"{n} {c}" for c, n in v["counts"].items() if n)
    parts.append(
        f"<div class='verdict {colour or ''}'><strong>{MARK.get(colour, '')} {head}</strong> — the last "
        f"stage, <code>{html.escape(v['stage'])}</code>: {counts or 'no figure to judge'}."
    )
    if v["problems"]:
        items = []
        for r, key, c in v["problems"][:6]:
            t = THRESHOLD_BY_KEY[key]
            who = f" ({html.escape(r['label'].split(' · ', 1)[1])})" if " · " in r["label"] else ""
            unit = "" if not t.unit or t.unit == "%" else " "
            items.append(
                f"<li><span class='{c}'>{MARK[c]}</span> {html.escape(t.label)}{who}: "
                f"{_fmt(r['values'][key], t.digits)}{unit}{html.escape(t.unit)} ({html.escape(t.rule())})"
                "</li>"
            )
        more = len(v["problems"]) - len(items)
        parts.append(
            "<ul>" + "".join(items) + (f"<li>and {more} more in the table below</li>" if more > 0 else "") + "</ul>"
        )
    parts.append("</div>")
    parts.append(
        "<p class='caption'>Per stage (and per person), the figures that say whether the capture is good, "
        "each judged green / amber / red (<a href='#thresholds'>how</a>; hover a cell for its rule).</p>"
    )
    parts.append(summary_table(rows))
    parts.append("</section>")
    return "\n".join(parts)


def _sequence_of(work: Path) -> str | None:
    """The sequence folder's name the store's latest instance was computed from (None without a store)."""
    from totalcapture.pipeline.engine.errors import StoreError
    from totalcapture.pipeline.engine.runner import store_location
    from totalcapture.pipeline.engine.store import ArtifactStore

    if not (work / "store.zarr" / "zarr.json").is_file():
        return None
    try:
        insts = ArtifactStore(store_location(str(work)), create=False).instances()
    except StoreError:
        return None
    names = {i.attrs.get("sequence_name") for i in insts if isinstance(i.attrs.get("sequence_name"), str)}
    return ", ".join(sorted(names)) or None


def evaluate_index(
    work: str | Path, results: dict, report_dir: str | Path, sequence: str | None = None, overlay_frames: int = 3
) -> Path:
    """`totalcapture evaluate`'s REPORT/index.html: the last fitted stage's mesh over `overlay_frames` frames of
    every camera's images (one sheet per camera; 0: none), when the run has one, then the page
    (`write_html_report`). (The demo's report adds two cameras at full size with the silhouette IoU of every frame,
    `overlays.write_overlays`: a minute on the demo sample.)"""
    from totalcapture.pipeline.engine.runner import recovering

    return recovering(_evaluate_index, str(work), results, Path(report_dir), sequence, overlay_frames)


def _evaluate_index(work: str, results: dict, report_dir: Path, sequence: str | None, overlay_frames: int) -> Path:
    from totalcapture.pipeline.report.camera_sheets import mesh_stage, write_camera_sheets
    from totalcapture.pipeline.report.evaluate import STAGE_ORDER

    stage = mesh_stage(work, STAGE_ORDER, sequence)
    sheets = {}
    if stage is not None and overlay_frames > 0:
        sheets = write_camera_sheets(work, None, stage, report_dir, overlay_frames, sequence=sequence)
        for cam, why in sheets.get("skipped", {}).items():
            print(f"camera sheets: {cam} skipped ({why})")
    return _write_html_report(
        report_dir, results, Path(work), {"stage": stage} if stage else {}, sheets, None, None, sequence
    )

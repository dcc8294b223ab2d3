"""The training population of Adam (paper §5): many simulated clothed subjects, each captured in a few poses.

`simulate_dataset(out_dir, subjects=N, poses=P, held_out=H)` writes::

    OUT/subject_000/ ... subject_<N-1>/       one `simulate` sequence per training subject (P frames = P poses)
    OUT/dataset.yaml                          the training sequences (`schemas.dataset.DatasetManifest`)
    OUT/held_out/subject_<N>/ ...             the H held-out subjects (never listed in OUT/dataset.yaml)
    OUT/held_out/dataset.yaml                 the held-out sequences
    OUT/population.json                       per subject: seed, height, build scale, outfit, split

Every subject is one call of `pipeline.sim.simulate.simulate` (the same files as `totalcapture simulate`); what
differs per subject is its `SimulationConfig`: the seed (identity, motion, appearance, cameras, noise), a target
stature (the "wide" population, heights stratified over `height_range_m` so the population spans it), the identity
spread (builds from slim to broad) and an outfit class (skirt / shorts / trousers x short / long sleeves x short /
long hair) met by the seed's own clothing draw (`tasks.sim.clothing.random_garments`). The poses are the frames of
the "gesture" motion `POSE_INTERVAL_S` apart (the sequence's fps is 1 / interval): far enough apart to be different
poses (arms, torso twist, head, fingers, expression), with the identity fixed over the sequence.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml
from totalcapture.pipeline.io import layout
from totalcapture.schemas.simulation import PRESETS, SimulationConfig
from totalcapture.tasks.sim.clothing import Garments, random_garments
from totalcapture.tasks.sim.subject import SEED_CLOTHING, SEED_POPULATION, seeded_rng

log = logging.getLogger(__name__)

POSE_INTERVAL_S = 2.0
"""Seconds of the gesture motion between two captured poses (its slowest waves have periods of 5-30 s)."""
BUILD_SCALE_RANGE = (0.4, 1.4)
"""Range of the identity spread (`SimulationConfig.identity_scale`) drawn per subject: slim to broad builds."""
LOWER = ("trousers", "shorts", "skirt")
SLEEVES = ("short", "long")
HAIR = ("short", "long")
OUTFITS = tuple(itertools.product(LOWER, SLEEVES, HAIR))
"""Outfit classes (lower garment, sleeves, hair), assigned to the subjects in a shuffled round robin."""
_SEED_TRIES = 1000
"""Candidate seeds tried per subject for its outfit class (the rarest class is drawn with p ~ 0.06)."""
DATASET_FILE = "dataset.yaml"
HELD_OUT_DIR = "held_out"


@dataclass(frozen=True)
class SubjectSpec:
    """One simulated subject of the population."""

    name: str
    split: str
    """"train" or "held_out"."""
    seed: int
    height_m: float
    """Target stature of the unclothed rest body, metres."""
    build_scale: float
    """Identity spread (`SimulationConfig.identity_scale`)."""
    outfit: tuple[str, str, str]
    """(lower garment, sleeves, hair) class met by the seed's clothing draw."""


def outfit_class(g: Garments) -> tuple[str, str, str]:
    """(lower, sleeves, hair) class of a drawn outfit: skirt / shorts (ends above the knee) / trousers, short /
    long sleeves (ending on the upper arm / the forearm), short / long hair (down the nape by < / >= 4 cm)."""
    lower = "skirt" if g.skirt else ("shorts" if g.leg_end < 1.0 else "trousers")
    return lower, "short" if g.sleeve < 1.0 else "long", "short" if g.hair_back < 0.04 else "long"


def _seed_for(outfit: tuple[str, str, str], first: int, thickness: tuple[float, float]) -> int:
    """The first seed from `first` whose clothing draw is of class `outfit`."""
    for seed in range(first, first + _SEED_TRIES):
        if outfit_class(random_garments(seeded_rng(seed, SEED_CLOTHING), thickness)) == outfit:
            return seed
    raise RuntimeError(f"no seed in {first}..{first + _SEED_TRIES - 1} draws outfit {outfit}")  # p < 1e-25


def plan_population(
    subjects: int, held_out: int, seed: int = 0, base: SimulationConfig | None = None
) -> list[SubjectSpec]:
    """The subjects of a dataset: `subjects` training then `held_out` held-out ones, names unique over both.

    Heights are stratified over `base.height_range_m` per split (subject i of n in stratum i, jittered within its
    middle 60 %, strata shuffled), so any two subjects of a split differ by at least 0.4 / n of the range."""
    if subjects < 1:
        raise ValueError(f"subjects: expected >= 1, got {subjects}")
    if held_out < 0:
        raise ValueError(f"held_out: expected >= 0, got {held_out}")
    if seed < 0:
        raise ValueError(f"seed: expected >= 0, got {seed}")
    base = SimulationConfig() if base is None else base
    lo, hi = base.height_range_m
    rng = seeded_rng(seed, SEED_POPULATION, 1)
    outfits = [OUTFITS[i] for i in rng.permutation(len(OUTFITS))]
    specs: list[SubjectSpec] = []
    index = 0
    for split, n in (("train", subjects), (HELD_OUT_DIR, held_out)):
        strata = rng.permutation(n)
        for i in range(n):
            h = lo + (strata[i] + 0.5 + rng.uniform(-0.3, 0.3)) / n * (hi - lo)
            outfit = outfits[index % len(outfits)]
            specs.append(
                SubjectSpec(
                    name=f"subject_{index:03d}",
                    split=split,
                    seed=_seed_for(outfit, (seed * 10_000 + index) * _SEED_TRIES, base.clothing_thickness_m),
                    height_m=round(float(h), 4),
                    build_scale=round(float(rng.uniform(*BUILD_SCALE_RANGE)), 3),
                    outfit=outfit,
                )
            )
            index += 1
    return specs


def subject_config(spec: SubjectSpec, poses: int, base: SimulationConfig) -> SimulationConfig:
    """The `SimulationConfig` of one subject: `base` with its seed, stature, build, P frames of gesture poses."""
    return SimulationConfig.model_validate(
        {
            **base.model_dump(),
            "frames": poses,
            "fps": 1.0 / POSE_INTERVAL_S,
            "motion": "gesture",
            "seed": spec.seed,
            "population": "wide",
            "height_range_m": (spec.height_m, spec.height_m),
            "identity_scale": spec.build_scale,
        }
    )


DEFAULT_BASE = SimulationConfig(views=16, eval_views=2, width=480, height=270, point_stride_px=1)
"""The per-subject capture of a quick dataset run: quarter-size images, every depth pixel fused (the same cloud
density as the 960-pixel default with stride 2: about 28 k points per frame); the subject fields are set per
subject."""


@contextlib.contextmanager
def _shared_scheduler(scheduler: str, workers: int | None) -> Iterator[str]:
    """One LocalCluster for every subject ('local'), passed on as its address; other schedulers as given."""
    if scheduler != "local":
        yield scheduler
        return
    import os

    from distributed import LocalCluster

    n = workers or os.cpu_count() or 1
    with LocalCluster(
        n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=logging.WARNING
    ) as cluster:
        yield cluster.scheduler_address


def simulate_dataset(
    out_dir: str | Path,
    subjects: int = 4,
    poses: int = 3,
    held_out: int = 2,
    seed: int = 0,
    base: SimulationConfig | None = None,
    scheduler: str = "local",
    workers: int | None = None,
    progress: bool = True,
    splits: tuple[str, ...] = ("train", HELD_OUT_DIR),
) -> Path:
    """Simulate a population (module docstring) into `out_dir`; returns the training dataset file.

    Args:
        out_dir: dataset folder (created; files of the same names are overwritten).
        subjects: training subjects N >= 1. poses: frames (poses) per subject P >= 1. held_out: held-out subjects.
        seed: seed of the population (subject seeds, heights, builds, outfits).
        base: the capture every subject shares (cameras count, image size, noise); default `DEFAULT_BASE`.
        scheduler / workers: as `simulate` (one cluster serves every subject with 'local').
        splits: the splits simulated ("train", "held_out"): the population is planned in full either way, so the
            held-out subjects of `splits=("held_out",)` are those of a whole run with the same arguments (the ones an
            existing build of that training population never saw). The dataset files and `population.json` list
            the simulated subjects only.
    """
    from totalcapture.pipeline.engine import scheduling
    from totalcapture.pipeline.sim.simulate import load_groundtruth_model, simulate

    if poses < 1:
        raise ValueError(f"poses: expected >= 1 pose per subject, got {poses}")
    base = DEFAULT_BASE if base is None else base
    unknown = set(splits) - {"train", HELD_OUT_DIR}
    if unknown or not splits:
        raise ValueError(f"splits: expected some of 'train', {HELD_OUT_DIR!r}, got {list(splits)}")
    specs = [s for s in plan_population(subjects, held_out, seed, base) if s.split in splits]
    scheduling.validate_scheduler(scheduler)
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    model = load_groundtruth_model()
    t0 = time.perf_counter()
    records = []
    with _shared_scheduler(scheduler, workers) as sched:
        for spec in specs:
            folder = out / spec.name if spec.split == "train" else out / HELD_OUT_DIR / spec.name
            simulate(
                folder,
                subject_config(spec, poses, base),
                scheduler=sched,
                workers=workers,
                progress=progress,
                model=model,
            )
            measured = float(np.load(layout.gt_regions_file(folder))["height_m"])
            records.append(
                {
                    **asdict(spec),
                    "outfit": list(spec.outfit),
                    "measured_height_m": round(measured, 4),
                    "path": str(folder.relative_to(out)),
                }
            )
            log.info("%s: %s, %.2f m, build %.2f, %s", spec.name, spec.split, measured, spec.build_scale, spec.outfit)
    for split, root in (("train", out), (HELD_OUT_DIR, out / HELD_OUT_DIR)):
        names = [s.name for s in specs if s.split == split]
        if not names:
            continue
        doc = {
            "name": f"adam_{'population' if split == 'train' else 'held_out'}",
            "sequences": [{"path": n, "name": n} for n in names],
        }
        root.mkdir(parents=True, exist_ok=True)
        (root / DATASET_FILE).write_text(yaml.safe_dump(doc, sort_keys=False))
    summary = {
        "subjects": subjects,
        "poses": poses,
        "held_out": held_out,
        "splits": list(splits),
        "seed": seed,
        "pose_interval_s": POSE_INTERVAL_S,
        "base": base.model_dump(
            mode="json", exclude={"frames", "fps", "motion", "seed", "population", "height_range_m", "identity_scale"}
        ),
        "seconds": round(time.perf_counter() - t0, 2),
        "population": records,
    }
    (out / "population.json").write_text(json.dumps(summary, indent=1))
    return out / DATASET_FILE


def simulate_dataset_main(args) -> int:
    """`totalcapture simulate-dataset`: options left at None take `DEFAULT_BASE`."""
    fields = {k: getattr(args, k) for k in ("views", "eval_views", "width", "height", "noise_scale", "clothing")}
    preset = PRESETS[getattr(args, "preset", None) or "legacy"]
    base = SimulationConfig.model_validate(
        {**DEFAULT_BASE.model_dump(), **preset, **{k: v for k, v in fields.items() if v is not None}}
    )
    t0 = time.perf_counter()
    path = simulate_dataset(
        args.out,
        args.subjects,
        args.poses,
        args.held_out,
        args.seed,
        base,
        args.scheduler,
        args.workers,
        progress=not args.no_progress,
    )
    pop = json.loads((path.parent / "population.json").read_text())["population"]
    heights = [p["measured_height_m"] for p in pop]
    print(
        f"simulated {args.subjects} training + {args.held_out} held-out subjects x {args.poses} poses "
        f"(heights {min(heights):.2f}-{max(heights):.2f} m) into {path.parent} in {time.perf_counter() - t0:.1f} s"
    )
    print(f"training dataset: {path}")
    if args.held_out:
        print(f"held-out dataset: {path.parent / HELD_OUT_DIR / DATASET_FILE}")
    return 0


__all__ = [
    "SubjectSpec",
    "outfit_class",
    "plan_population",
    "simulate_dataset",
    "simulate_dataset_main",
    "subject_config",
]

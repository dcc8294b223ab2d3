"""Detector-like 2D keypoint errors: heavy tails, limb- and time-correlated errors, whole-limb swaps, misses.

The statistics are matched to what the built-in MediaPipe Holistic detector (`pipeline.detect.holistic`,
`benchmarks/detector_accuracy.py`) does on 1920x1080 simulator renders (4 frames, 8 cameras; median / 90th
percentile pixel error): body 14.4 / 30.4 px, left hand 4.1 / 23.8, right hand 3.0 / 8.4, face 3.9 / 9.6 px.
The hands' pooled core (median 3.5 px, p90/median 2.8 as the right hand; the left hand's longer tail is the
handedness swaps, drawn separately here) gives `HAND_PX`.

Model, per view v, keypoint k, frame f (`DetectorSeries`, drawn once for the whole sequence):

- error = s_g * (width / reference_width) * (d_ref / depth) * difficulty * w * e, where s_g is the group's
  bivariate Student-t scale and w = sqrt(nu / chi2_nu) its mixing variable (so |error| has the stated median and
  90th percentile at the reference width and distance), and e a unit bivariate Gaussian made of a part shared by
  the keypoints of one limb (`LIMB_SHARE` of the variance) and a part of the keypoint's own, both AR(1) over the
  frames (`RHO_LIMB`, `RHO_KEYPOINT` per frame at 30 fps);
- difficulty grows with occlusion and motion blur; the confidence is a function of the same difficulty, the
  apparent size and a random jitter -- informative, but never computed from the drawn error;
- whole-limb left/right swaps (both arms, both legs, both hands) are two-state Markov chains per view, switched
  on more often in views that see the subject's back (`SWAP_ON_FRONT`, `SWAP_ON_BACK`, mean duration
  1 / `SWAP_OFF` frames); a swapped limb keeps normal confidences (detectors are confident about swaps);
- hands and the face are missed as a whole with a probability that grows as their apparent size (at the
  reference width: the detector is taken to work on person crops) falls and their image motion (blur) grows.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from totalcapture.schemas.keypoints import BODY_25, TOTAL_137

BODY_PX = (14.4, 30.4)
"""Body median and 90th-percentile error, pixels at 1920 px width (measured, MediaPipe on simulator renders)."""
HAND_PX = (3.5, 9.8)
"""Hand median and 90th percentile, pixels at 1920 px (pooled median; the right hand's tail ratio 2.8)."""
FACE_PX = (3.9, 9.6)
"""Face median and 90th percentile, pixels at 1920 px (measured)."""
REFERENCE_DEPTH_M = 2.75
"""Camera distance at which the figures above were measured (the default dome's mean radius), metres."""
LIMB_SHARE = 0.6
"""Share of the error variance common to all keypoints of one limb (hand, face, arm, leg, head, torso)."""
RHO_LIMB, RHO_KEYPOINT = 0.85, 0.5
"""Frame-to-frame correlation of the limb-shared and the per-keypoint error components."""
SWAP_ON_FRONT, SWAP_ON_BACK, SWAP_OFF = 0.002, 0.01, 0.3
"""Per-frame probabilities that a left/right swap of a limb pair starts (front / back view) and ends."""
SCALE_CALIBRATION = np.array([0.8, 0.65, 0.65])
"""Factor on each group's Student-t scale (GROUP_* order) so that the *realised* errors -- with occlusion, blur,
swaps and offsets on top -- have the measured median (checked by `tests/tasks/sim/test_detector_noise.py`)."""
HAND_SIZE50_PX, FACE_SIZE50_PX, SIZE_WIDTH = 50.0, 55.0, 0.25
"""Apparent size (bounding-box diagonal, pixels at the reference width) at which a hand / the face is found
half of the time, and the width of that logistic in log-size."""
BLUR0_PX = 40.0
"""Image motion (pixels per frame at the reference width) beyond 5 px that divides the detection odds by e."""
CONF_BASE = np.array([0.85, 0.8, 0.85])
"""Typical confidence of a clean body / hand / face keypoint (indexed by GROUP_*)."""

LIMB_NAMES = ("head", "torso", "right_arm", "left_arm", "right_leg", "left_leg", "hand_left", "hand_right", "face")
SWAP_PAIRS = ("arms", "legs", "hands")


def _limbs() -> np.ndarray:
    body = {
        "head": ("Nose", "REye", "LEye", "REar", "LEar"),
        "torso": ("Neck", "MidHip"),
        "right_arm": ("RShoulder", "RElbow", "RWrist"),
        "left_arm": ("LShoulder", "LElbow", "LWrist"),
        "right_leg": ("RHip", "RKnee", "RAnkle", "RBigToe", "RSmallToe", "RHeel"),
        "left_leg": ("LHip", "LKnee", "LAnkle", "LBigToe", "LSmallToe", "LHeel"),
    }
    out = np.full(len(TOTAL_137), -1, dtype=np.int64)
    for limb, names in body.items():
        for n in names:
            out[BODY_25.index(n)] = LIMB_NAMES.index(limb)
    for part in ("hand_left", "hand_right"):
        out[TOTAL_137.slices[part]] = LIMB_NAMES.index(part)
    out[TOTAL_137.slices["face70"]] = LIMB_NAMES.index("face")
    if (out < 0).any():
        raise RuntimeError(f"limb table: keypoints {np.flatnonzero(out < 0).tolist()} have no limb")
    return out


LIMB_OF_KEYPOINT = _limbs()
"""(137,) limb index (into LIMB_NAMES) of each TOTAL_137 keypoint."""


def _pairs(a: tuple[str, ...], b: tuple[str, ...]) -> np.ndarray:
    return np.array([[BODY_25.index(x), BODY_25.index(y)] for x, y in zip(a, b)])


_ARM_PAIRS = _pairs(("RShoulder", "RElbow", "RWrist"), ("LShoulder", "LElbow", "LWrist"))
_LEG_PAIRS = _pairs(
    ("RHip", "RKnee", "RAnkle", "RBigToe", "RSmallToe", "RHeel"),
    ("LHip", "LKnee", "LAnkle", "LBigToe", "LSmallToe", "LHeel"),
)
_HAND_PAIRS = np.stack(
    [np.arange(137)[TOTAL_137.slices["hand_left"]], np.arange(137)[TOTAL_137.slices["hand_right"]]], 1
)
SWAP_INDEX = (_ARM_PAIRS, _LEG_PAIRS, _HAND_PAIRS)
"""Per swap pair (arms, legs, hands): (n, 2) TOTAL_137 indices exchanged by a swap."""


@functools.lru_cache(maxsize=16)
def student_t_fit(median: float, p90: float) -> tuple[float, float]:
    """(scale, nu) of the bivariate Student-t whose radial error |e| has this median and 90th percentile.

    |e|^2 / (2 scale^2) follows F(2, nu); nu is solved for the ratio p90 / median (> 1.82, the Gaussian's)."""
    from scipy.optimize import brentq
    from scipy.stats import f as f_dist

    if not 0 < median < p90:
        raise ValueError(f"student_t_fit: expected 0 < median < p90, got {median}, {p90}")

    def ratio(nu: float) -> float:
        return float(np.sqrt(f_dist.ppf(0.9, 2, nu) / f_dist.ppf(0.5, 2, nu)))

    target = p90 / median
    if target <= ratio(1e4):
        nu = 1e4  # practically Gaussian
    else:
        nu = float(brentq(lambda n: ratio(n) - target, 0.6, 1e4))
    scale = median / np.sqrt(2.0 * f_dist.ppf(0.5, 2, nu))
    return float(scale), nu


def group_t_params() -> np.ndarray:
    """(3, 2) Student-t (scale px at 1920 px, nu) of the body, hand and face groups (GROUP_* order)."""
    return np.array([student_t_fit(*BODY_PX), student_t_fit(*HAND_PX), student_t_fit(*FACE_PX)])


@dataclasses.dataclass(frozen=True)
class DetectorSeries:
    """The random parts of the detector errors of a whole sequence (F frames, V views, K = 137 keypoints)."""

    gauss: np.ndarray
    """(F, V, K, 2) unit Gaussian errors, limb- and time-correlated."""
    mix: np.ndarray
    """(F, V, K) Student-t mixing factor sqrt(nu / chi2_nu) of each keypoint's group (1 = Gaussian)."""
    swaps: np.ndarray
    """(F, V, 3) bool: arms / legs / hands left-right swapped."""
    conf_jitter: np.ndarray
    """(F, V, K) uniform in [0.75, 1]: the confidence's own randomness."""
    miss_u: np.ndarray
    """(F, V, 2) uniform: draws deciding whether the hands / the face are found (columns: hands, face)."""

    def frame(self, f: int) -> DetectorSeries:
        """The series of frame index `f` only (arrays keep a leading frame axis of 1)."""
        sl = slice(f, f + 1)
        return DetectorSeries(self.gauss[sl], self.mix[sl], self.swaps[sl], self.conf_jitter[sl], self.miss_u[sl])


def _ar1(rng: np.random.Generator, shape: tuple[int, ...], rho: float) -> np.ndarray:
    """(F, ...) unit-variance AR(1) series along axis 0."""
    z = rng.standard_normal(shape)
    out = np.empty(shape)
    out[0] = z[0]
    c = np.sqrt(1.0 - rho**2)
    for f in range(1, shape[0]):
        out[f] = rho * out[f - 1] + c * z[f]
    return out


def draw_series(rng: np.random.Generator, back_view: np.ndarray) -> DetectorSeries:
    """Draw the detector errors of a sequence.

    Args:
        rng: random generator (consumed in a fixed order).
        back_view: (F, V) bool, the view sees the subject's back at that frame (more swaps).
    """
    back_view = np.asarray(back_view, dtype=bool)
    if back_view.ndim != 2:
        raise ValueError(f"back_view: expected (frame, view), got shape {back_view.shape}")
    n_f, n_v = back_view.shape
    n_k, n_l = len(TOTAL_137), len(LIMB_NAMES)
    limb = _ar1(rng, (n_f, n_v, n_l, 2), RHO_LIMB)[:, :, LIMB_OF_KEYPOINT]
    own = _ar1(rng, (n_f, n_v, n_k, 2), RHO_KEYPOINT)
    gauss = np.sqrt(LIMB_SHARE) * limb + np.sqrt(1.0 - LIMB_SHARE) * own
    nu = group_t_params()[:, 1][TOTAL_137.group]  # (K,)
    chi2 = rng.chisquare(np.broadcast_to(nu, (n_f, n_v, n_k)))
    mix = np.sqrt(nu / np.maximum(chi2, 1e-12))
    u_on = rng.random((n_f, n_v, 3))
    u_off = rng.random((n_f, n_v, 3))
    p_on = np.where(back_view, SWAP_ON_BACK, SWAP_ON_FRONT)[..., None]
    swaps = np.zeros((n_f, n_v, 3), dtype=bool)
    state = u_on[0] < p_on[0] / (p_on[0] + SWAP_OFF)  # start from the stationary distribution
    for f in range(n_f):
        if f:
            state = np.where(state, u_off[f] >= SWAP_OFF, u_on[f] < p_on[f])
        swaps[f] = state
    swaps[..., 2] |= swaps[..., 0]  # hand crops follow the wrists: an arm swap swaps the hands
    conf_jitter = rng.uniform(0.75, 1.0, (n_f, n_v, n_k))
    miss_u = rng.random((n_f, n_v, 2))
    return DetectorSeries(gauss, mix, swaps, conf_jitter, miss_u)


def part_found_probability(size_ref_px: np.ndarray, blur_ref_px: np.ndarray, size50_px: float) -> np.ndarray:
    """Probability that a hand / the face is detected, from its apparent size and image motion (both pixels at
    the reference width): a logistic in log-size times exp(-max(blur - 5, 0) / BLUR0_PX)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (np.log(np.maximum(size_ref_px, 1e-6)) - np.log(size50_px)) / SIZE_WIDTH
    p = 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
    p = p * np.exp(-np.maximum(np.nan_to_num(blur_ref_px, nan=0.0) - 5.0, 0.0) / BLUR0_PX)
    return np.where(np.isfinite(size_ref_px), p, 0.0)


__all__ = [
    "BODY_PX",
    "FACE_PX",
    "HAND_PX",
    "LIMB_NAMES",
    "LIMB_OF_KEYPOINT",
    "SWAP_INDEX",
    "DetectorSeries",
    "draw_series",
    "group_t_params",
    "part_found_probability",
    "student_t_fit",
]

"""Every person in every image (issue 25): MediaPipe's person detector and landmark models, one pipeline per person.

Built only from what the mediapipe 0.10.14 wheel holds (nothing is downloaded): the BlazePose person detector
(`pose_detection.tflite`), the full pose landmark model, and Holistic's own hand and face subgraphs, wired as two
small MediaPipe graphs of the subgraphs the wheel registers:

- `PersonFinder`: the person detector on the whole image (the detector graph of MediaPipe's `PoseDetectionCpu`
  with its own score threshold, `person_score`), every detection turned into a body ROI
  (`tasks.detect.people.alignment_roi`);
- `PersonLandmarks`: Holistic for one person given its ROI: `PoseLandmarkByRoiCpu` (33 pose landmarks; no output
  when the model finds no person in the ROI), then `HandLandmarksLeftAndRightCpu` and `FaceLandmarksFromPoseCpu`
  (hands and face from the pose, with their own frame-to-frame tracking, as in Holistic). It also returns the ROI
  of the next frame from the pose model's auxiliary landmarks (MediaPipe's `PoseLandmarksToRoi`).

`CameraPeople` tracks one camera's people from frame to frame: each track runs its own `PersonLandmarks` on the
ROI its last landmarks give (no detection needed while a person is followed, as Holistic tracks its one person);
the person detector runs on every image and a detection no track explains starts a new track; a track whose
landmarks are lost ends; two tracks on the same body keep the older. A track's id is the OpenPose `person_id` of
its detections (per camera; unique in the sequence: the frame it started times 100 plus its rank then).

`PeopleDetector` runs every camera of a frame and then reasons across views (the paper's multi-view idea, top-down
from 3D): the people of all views are associated (`tasks.capture.association.associate`), and every 3D person is
projected into the views where it is in the image but was not found (a person the detector missed, seen from
behind or half hidden); its projected body gives the ROI a new track starts from (`propose`). Cameras without
calibration (the `totalcapture detect` command on one camera) skip this.
"""

from __future__ import annotations

import dataclasses
import logging
import warnings

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import TOTAL_137
from totalcapture.schemas.multiperson import AssociationConfig
from totalcapture.tasks.detect.mediapipe_layout import holistic_to_total137
from totalcapture.tasks.detect.people import (
    alignment_roi,
    body_confidence,
    body_roi,
    is_duplicate,
    keep_distinct,
    roi_visible,
    same_person,
)

log = logging.getLogger(__name__)

_N_KP = len(TOTAL_137)

_FINDER_GRAPH = """
input_stream: "image"
output_stream: "detections"
node {{ calculator: "ImageToTensorCalculator" input_stream: "IMAGE:image" output_stream: "TENSORS:input_tensors"
  output_stream: "LETTERBOX_PADDING:letterbox_padding"
  options: {{ [mediapipe.ImageToTensorCalculatorOptions.ext] {{ output_tensor_width: 224 output_tensor_height: 224
    keep_aspect_ratio: true output_tensor_float_range {{ min: -1.0 max: 1.0 }} border_mode: BORDER_ZERO }} }} }}
node {{ calculator: "InferenceCalculator" input_stream: "TENSORS:input_tensors" output_stream: "TENSORS:detection_tensors"
  options: {{ [mediapipe.InferenceCalculatorOptions.ext] {{
    model_path: "mediapipe/modules/pose_detection/pose_detection.tflite" delegate {{ xnnpack {{}} }} }} }} }}
node {{ calculator: "SsdAnchorsCalculator" output_side_packet: "anchors"
  options: {{ [mediapipe.SsdAnchorsCalculatorOptions.ext] {{ num_layers: 5 min_scale: 0.1484375 max_scale: 0.75
    input_size_height: 224 input_size_width: 224 anchor_offset_x: 0.5 anchor_offset_y: 0.5
    strides: 8 strides: 16 strides: 32 strides: 32 strides: 32 aspect_ratios: 1.0 fixed_anchor_size: true }} }} }}
node {{ calculator: "TensorsToDetectionsCalculator" input_stream: "TENSORS:detection_tensors"
  input_side_packet: "ANCHORS:anchors" output_stream: "DETECTIONS:unfiltered_detections"
  options: {{ [mediapipe.TensorsToDetectionsCalculatorOptions.ext] {{ num_classes: 1 num_boxes: 2254 num_coords: 12
    box_coord_offset: 0 keypoint_coord_offset: 4 num_keypoints: 4 num_values_per_keypoint: 2 sigmoid_score: true
    score_clipping_thresh: 100.0 reverse_output_order: true x_scale: 224.0 y_scale: 224.0 h_scale: 224.0
    w_scale: 224.0 min_score_thresh: {threshold} }} }} }}
node {{ calculator: "NonMaxSuppressionCalculator" input_stream: "unfiltered_detections"
  output_stream: "filtered_detections"
  options: {{ [mediapipe.NonMaxSuppressionCalculatorOptions.ext] {{ min_suppression_threshold: 0.3
    overlap_type: INTERSECTION_OVER_UNION algorithm: WEIGHTED }} }} }}
node {{ calculator: "DetectionLetterboxRemovalCalculator" input_stream: "DETECTIONS:filtered_detections"
  input_stream: "LETTERBOX_PADDING:letterbox_padding" output_stream: "DETECTIONS:detections" }}
"""
"""MediaPipe's `PoseDetectionCpu` graph (0.10.14) with the score threshold as a setting."""

_LANDMARK_GRAPH = """
input_stream: "image"
input_stream: "roi"
output_stream: "pose_landmarks"
output_stream: "auxiliary_landmarks"
output_stream: "left_hand_landmarks"
output_stream: "right_hand_landmarks"
output_stream: "face_landmarks"
input_side_packet: "model_complexity"
input_side_packet: "enable_segmentation"
input_side_packet: "refine_face_landmarks"
node { calculator: "PoseLandmarkByRoiCpu" input_side_packet: "MODEL_COMPLEXITY:model_complexity"
  input_side_packet: "ENABLE_SEGMENTATION:enable_segmentation" input_stream: "IMAGE:image" input_stream: "ROI:roi"
  output_stream: "LANDMARKS:pose_landmarks" output_stream: "AUXILIARY_LANDMARKS:auxiliary_landmarks" }
node { calculator: "HandLandmarksLeftAndRightCpu" input_stream: "IMAGE:image"
  input_stream: "POSE_LANDMARKS:pose_landmarks" output_stream: "LEFT_HAND_LANDMARKS:left_hand_landmarks"
  output_stream: "RIGHT_HAND_LANDMARKS:right_hand_landmarks" }
node { calculator: "SplitNormalizedLandmarkListCalculator" input_stream: "pose_landmarks"
  output_stream: "face_landmarks_from_pose"
  options { [mediapipe.SplitVectorCalculatorOptions.ext] { ranges { begin: 0 end: 11 } } } }
node { calculator: "FaceLandmarksFromPoseCpu" input_stream: "IMAGE:image"
  input_stream: "FACE_LANDMARKS_FROM_POSE:face_landmarks_from_pose" output_stream: "FACE_LANDMARKS:face_landmarks"
  input_side_packet: "REFINE_LANDMARKS:refine_face_landmarks" }
"""
"""Holistic (`HolisticLandmarkCpu` of 0.10.14) with the pose detection replaced by a given ROI."""
_PRESENCE_PARAM = "poselandmarkbyroicpu__tensorstoposelandmarksandsegmentation__ThresholdingCalculator.threshold"


@dataclasses.dataclass(frozen=True)
class PeopleSettings:
    """The multi-person detector's options (`DetectConfig` holds them for the stage)."""

    max_people: int = 8
    """At most this many people per image (the best tracked first, then new ones by detector score)."""
    person_score: float = 0.2
    """Score a person detection needs to start a track (low: a ROI without a person is refused by the landmark
    model's presence score, so a low threshold costs time, not false people)."""
    tiles: bool = True
    """Also run the person detector on the two end squares of a landscape image (far-away people)."""
    mask_rounds: int = 1
    """Then the detector runs again on the image with the people found painted over, up to this many times while
    it finds new people (it misses people next to more prominent ones)."""
    min_start_confidence: float = 0.55
    """A new track needs this mean body confidence (the landmarks' visibility over the 25 BODY_25 points, missing
    ones 0): a region holding parts of people already found gives a few uncertain landmarks."""
    retry_frames: int = 5
    """A detection whose ROI held no new person is not tried again at the same place for this many frames."""
    min_tracking_confidence: float = 0.5
    """Pose presence the landmark model needs in a ROI (MediaPipe's `min_tracking_confidence`); below, no person."""
    refine_face_landmarks: bool = True
    part_confidence: float = 0.8
    duplicate_fraction: float = 0.12
    """Two detections of one image whose body keypoints lie within this fraction of the person's size (median) are
    one person (`tasks.detect.people.same_person`)."""
    covered: float = 0.6
    """... and so is one with this fraction of its body keypoints inside an earlier one's body (`inside_fraction`)."""
    from_3d: bool = True
    """Propose ROIs from the people associated across views, projected into the views that missed them."""
    association: AssociationConfig = AssociationConfig()
    """Grouping the views' people for the 3D proposals."""
    min_projected_keypoints: int = 8
    """A 3D person is proposed in a view where at least this many of its body keypoints project into the image."""
    proposal_fraction: float = 0.3
    """A proposed person is kept when the landmarks found lie within this fraction of its size of the projected
    body (median): the person found is the one proposed."""


def _mediapipe():
    from totalcapture.pipeline.detect.holistic import require_mediapipe

    require_mediapipe()
    from mediapipe.calculators.core import split_vector_calculator_pb2  # noqa: F401  (registers the options)
    from mediapipe.calculators.tensor import (  # noqa: F401
        image_to_tensor_calculator_pb2,
        inference_calculator_pb2,
        tensors_to_detections_calculator_pb2,
    )
    from mediapipe.calculators.tflite import ssd_anchors_calculator_pb2  # noqa: F401
    from mediapipe.calculators.util import non_max_suppression_calculator_pb2  # noqa: F401
    from mediapipe.framework.formats import rect_pb2
    from mediapipe.python.solution_base import SolutionBase

    return SolutionBase, rect_pb2


class PersonFinder:
    """The BlazePose person detector on whole images: ROIs (pixels) and scores."""

    def __init__(self, min_score: float = 0.5):
        solution, _ = _mediapipe()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # protobuf's deprecation warning
            self._graph = solution(graph_config=_FINDER_GRAPH.format(threshold=float(min_score)))

    def find(self, rgb: np.ndarray, tiles: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """rois (n, 4) pixels, scores (n,), best first. With `tiles`, also on the image's two end squares (a
        landscape image; the detector sees a 224-pixel image, so far-away people are found on the larger scale of a
        tile), detections of one person merged (the best kept)."""
        h, w = rgb.shape[:2]
        rois, scores = self._find(rgb, 0)
        if tiles and w > 1.2 * h:
            for x0 in (0, w - h):
                r, s = self._find(rgb[:, x0 : x0 + h], x0)
                rois, scores = np.concatenate([rois, r]), np.concatenate([scores, s])
        order = np.argsort(-scores, kind="stable")
        rois, scores = rois[order], scores[order]
        keep = np.ones(len(rois), bool)
        for i in range(len(rois)):
            for j in range(i):
                if keep[j] and np.hypot(*(rois[i, :2] - rois[j, :2])) < 0.2 * max(rois[i, 2], rois[j, 2]):
                    keep[i] = False
                    break
        return rois[keep], scores[keep]

    def _find(self, rgb: np.ndarray, x0: int) -> tuple[np.ndarray, np.ndarray]:
        h, w = rgb.shape[:2]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # protobuf's deprecation warning, on every call
            res = self._graph.process({"image": np.ascontiguousarray(rgb)})
        rois, scores = [], []
        for d in res.detections or ():
            k = d.location_data.relative_keypoints
            roi = alignment_roi(np.array([k[0].x * w, k[0].y * h]), np.array([k[1].x * w, k[1].y * h]))
            roi[0] += x0
            rois.append(roi)
            scores.append(float(d.score[0]))
        return np.asarray(rois, np.float64).reshape(-1, 4), np.asarray(scores, np.float64)

    def close(self) -> None:
        self._graph.close()


class PersonLandmarks:
    """Holistic for one person, driven by a ROI: TOTAL_137 keypoints and the next frame's ROI."""

    def __init__(self, settings: PeopleSettings = PeopleSettings()):
        solution, self._rect = _mediapipe()
        self.settings = settings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._graph = solution(
                graph_config=_LANDMARK_GRAPH,
                side_inputs={
                    "model_complexity": 1,
                    "enable_segmentation": False,
                    "refine_face_landmarks": settings.refine_face_landmarks,
                },
                calculator_params={_PRESENCE_PARAM: settings.min_tracking_confidence},
            )

    def reset(self) -> None:
        """Forget the hands' and face's tracking (before following another person)."""
        self._graph.reset()

    def run(self, rgb: np.ndarray, roi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(137, 3) float32 keypoints and the next ROI (4,), or None when the ROI holds no person."""
        h, w = rgb.shape[:2]
        cx, cy, side, rot = (float(x) for x in roi)
        rect = self._rect.NormalizedRect(
            x_center=cx / w, y_center=cy / h, width=side / w, height=side / h, rotation=rot
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = self._graph.process({"image": rgb, "roi": rect})
        if res.pose_landmarks is None:
            return None
        pose = np.array([(p.x * w, p.y * h, p.visibility) for p in res.pose_landmarks.landmark], np.float64)
        scale = np.array([w, h], np.float64)

        def xy(lms):
            return None if lms is None else np.array([(p.x, p.y) for p in lms.landmark], np.float64) * scale

        kp = holistic_to_total137(
            pose,
            xy(res.left_hand_landmarks),
            xy(res.right_hand_landmarks),
            xy(res.face_landmarks),
            (w, h),
            self.settings.part_confidence,
        )
        aux = xy(res.auxiliary_landmarks)
        nxt = alignment_roi(aux[0], aux[1]) if aux is not None and len(aux) >= 2 else roi
        return kp, nxt

    def close(self) -> None:
        self._graph.close()


class LandmarkPool:
    """`PersonLandmarks` pipelines, made when first needed and reused (reset) by later tracks."""

    def __init__(self, settings: PeopleSettings):
        self.settings = settings
        self._free: list[PersonLandmarks] = []
        self._all: list[PersonLandmarks] = []

    def take(self) -> PersonLandmarks:
        if self._free:
            g = self._free.pop()
            g.reset()
            return g
        g = PersonLandmarks(self.settings)
        self._all.append(g)
        return g

    def give(self, g: PersonLandmarks) -> None:
        self._free.append(g)

    def close(self) -> None:
        for g in self._all:
            g.close()
        self._all.clear()
        self._free.clear()


@dataclasses.dataclass
class Track:
    """One person followed in one camera."""

    id: int
    graph: PersonLandmarks
    roi: np.ndarray
    """The ROI of the next frame."""
    keypoints: np.ndarray | None = None
    """(137, 3) of the last frame it was seen."""
    origin: str = "detector"
    """How it started: "detector", "masked" (the detector on the image with the people found painted over) or
    "3d" (a person of other views, projected)."""


class CameraPeople:
    """One camera's people over consecutive frames (module docstring)."""

    def __init__(self, settings: PeopleSettings, pool: LandmarkPool):
        self.settings = settings
        self.pool = pool
        self.tracks: list[Track] = []
        self._started: dict[int, int] = {}  # frame -> tracks started then
        self._failed: list[tuple[int, np.ndarray]] = []  # (frame, roi) of detections that held no new person

    def reset(self) -> None:
        for t in self.tracks:
            self.pool.give(t.graph)
        self.tracks = []
        self._failed = []

    def _new_id(self, frame: int) -> int:
        k = self._started.get(frame, 0)
        self._started[frame] = k + 1
        return frame * 100 + k

    def _end(self, track: Track) -> None:
        self.pool.give(track.graph)
        self.tracks.remove(track)

    def step(self, rgb: np.ndarray, frame: int, finder: PersonFinder | None) -> None:
        """Follow the tracks into this image, start tracks from the detector's people no track explains."""
        for t in list(self.tracks):
            out = t.graph.run(rgb, t.roi)
            if out is None:
                self._end(t)
                continue
            t.keypoints, t.roi = out
        self._drop_duplicates()
        if finder is None:
            return
        retry = self.settings.retry_frames
        self._failed = [(f, r) for f, r in self._failed if frame - f < retry]
        image = rgb
        for round_ in range(1 + self.settings.mask_rounds):
            if round_:
                if not self.tracks or len(self.tracks) >= self.settings.max_people:
                    break
                image = mask_people(rgb, [t.keypoints for t in self.tracks])
            rois, scores = finder.find(image, self.settings.tiles)
            started = False
            for roi, score in zip(rois, scores):
                if score < self.settings.person_score or len(self.tracks) >= self.settings.max_people:
                    continue
                if any(_explained(roi, r) for _, r in self._failed):
                    continue
                if not round_ and any(_explained(roi, t.roi) for t in self.tracks):
                    continue  # (on a masked image the tracked people are painted over)
                if self.start(rgb, frame, roi, origin="masked" if round_ else "detector"):
                    started = True
                else:
                    self._failed.append((frame, roi))
            if round_ and not started:
                break

    def start(
        self, rgb: np.ndarray, frame: int, roi: np.ndarray, near: np.ndarray | None = None, origin: str = "detector"
    ) -> bool:
        """Start a track at `roi` if it holds a person who is none of the tracked ones (and, with `near` (25+, 3)
        the body it was proposed for, who is that person). Returns whether it did."""
        if len(self.tracks) >= self.settings.max_people:
            return False
        g = self.pool.take()
        out = g.run(rgb, roi)
        dup = self.settings.duplicate_fraction
        if out is None or any(is_duplicate(out[0], t.keypoints, dup, self.settings.covered) for t in self.tracks):
            self.pool.give(g)
            return False
        if body_confidence(out[0]) < self.settings.min_start_confidence:
            self.pool.give(g)
            return False
        if near is not None and not same_person(near, out[0], self.settings.proposal_fraction, min_common=3):
            self.pool.give(g)
            return False
        self.tracks.append(Track(self._new_id(frame), g, out[1], out[0], "3d" if near is not None else origin))
        return True

    def _drop_duplicates(self) -> None:
        keep = keep_distinct(
            [t.keypoints for t in self.tracks], self.settings.duplicate_fraction, self.settings.covered
        )
        for t, k in zip(list(self.tracks), keep):
            if not k:
                self._end(t)

    def people(self) -> tuple[list[np.ndarray], list[int]]:
        """This frame's people (137, 3) and their ids, in track order (oldest first)."""
        return [t.keypoints for t in self.tracks], [t.id for t in self.tracks]


def mask_people(rgb: np.ndarray, people: list[np.ndarray], grow: float = 0.06) -> np.ndarray:
    """A copy of the image with each person (137, 3) painted over: the convex hull of their confident keypoints,
    grown by `grow` of their size about its centre, in the image's median colour (so that the person detector,
    which finds the most prominent people, sees the others)."""
    import cv2
    from totalcapture.tasks.detect.people import convex_hull

    out = rgb.copy()
    colour = tuple(int(c) for c in np.median(rgb[::8, ::8].reshape(-1, 3), axis=0))
    for kp in people:
        ok = np.isfinite(kp[:, 0]) & (kp[:, 2] > 0)
        if ok.sum() < 3:
            continue
        hull = convex_hull(kp[ok, :2])
        if len(hull) < 3:
            continue
        centre = hull.mean(axis=0)
        size = float(np.ptp(kp[ok, :2], axis=0).max())
        d = hull - centre
        hull = centre + d * (1.0 + grow * size / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9))
        cv2.fillConvexPoly(out, np.round(hull).astype(np.int32), colour)
    return out


def _explained(roi: np.ndarray, other: np.ndarray, fraction: float = 0.15) -> bool:
    """Whether a detection's ROI is the same as `other` (a track's, or one that held nobody): its centre (the
    detector's mid-hip) lies within `fraction` of the other's side of the other's, and their sizes agree within a
    factor 1.5."""
    d = np.hypot(roi[0] - other[0], roi[1] - other[1])
    ratio = roi[2] / max(other[2], 1e-6)
    return bool(d < fraction * other[2] and 1 / 1.5 < ratio < 1.5)


class PeopleDetector:
    """Every person in every view of a frame, tracked per camera, with the 3D proposals (module docstring)."""

    def __init__(self, n_views: int, settings: PeopleSettings = PeopleSettings(), cameras: CameraArrays | None = None):
        self.settings = settings
        self.cameras = cameras
        self.pool = LandmarkPool(settings)
        self.finder = PersonFinder(settings.person_score)
        self.views = [CameraPeople(settings, self.pool) for _ in range(n_views)]
        self.proposed = 0
        """People found from 3D proposals (a detector miss made good), over the detector's life."""

    def __enter__(self) -> PeopleDetector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for v in self.views:
            v.reset()
        self.pool.close()
        self.finder.close()

    def reset_view(self, v: int) -> None:
        """Forget view `v`'s tracks (its next image does not follow the last one)."""
        self.views[v].reset()

    def detect(self, images: list[np.ndarray | None], frame: int) -> tuple[np.ndarray, np.ndarray]:
        """One frame of every view (None = no image): keypoints (view, person, 137, 3) float32 padded with NaN,
        NaN, 0 to `max_people`, ids (view, person) int32 (-1 = none), people of a view oldest track first."""
        for v, img in enumerate(images):
            if img is None:
                self.views[v].reset()
            else:
                self.views[v].step(img, frame, self.finder)
        if self.settings.from_3d and self.cameras is not None and self.cameras.n_views >= 2:
            self._propose_from_3d(images, frame)
        n = self.settings.max_people
        kp = np.full((len(images), n, _N_KP, 3), np.nan, np.float32)
        kp[..., 2] = 0.0
        ids = np.full((len(images), n), -1, np.int32)
        for v, cam in enumerate(self.views):
            people, pid = cam.people() if images[v] is not None else ([], [])
            for k, (p, i) in enumerate(zip(people[:n], pid[:n])):
                kp[v, k], ids[v, k] = p, i
        return kp, ids

    def _propose_from_3d(self, images: list[np.ndarray | None], frame: int) -> None:
        from totalcapture.tasks.capture.association import associate
        from totalcapture.tasks.geometry.camera import project_points

        per_view = [self.views[v].people()[0] if images[v] is not None else [] for v in range(len(images))]
        n_d = max(1, max(len(p) for p in per_view))
        det = np.full((1, len(images), n_d, _N_KP, 3), np.nan)
        det[..., 2] = 0.0
        for v, people in enumerate(per_view):
            for k, p in enumerate(people):
                det[0, v, k] = p
        if sum(len(p) > 0 for p in per_view) < 2:
            return
        assoc = associate(det, self.cameras, self.settings.association)
        cams = self.cameras
        size = cams.image_sizes()
        for p in range(assoc.detection.shape[1]):
            if assoc.n_views[0, p] < 2:
                continue
            body = assoc.body_world[0, p]  # (25, 3)
            proj = project_points(np.nan_to_num(body), cams.K, cams.dist, cams.R, cams.t)
            for v in np.flatnonzero(assoc.detection[0, p] < 0):
                if images[v] is None:
                    continue
                uv = proj.uv[v].copy()
                w, h = (int(x) for x in size[v])
                inside = np.isfinite(body[:, 0]) & (proj.depth[v] > 0.1)
                inside &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
                if inside.sum() < self.settings.min_projected_keypoints:
                    continue
                uv[~(np.isfinite(body[:, 0]) & (proj.depth[v] > 0.1))] = np.nan
                roi = body_roi(uv)
                if roi is None or not roi_visible(roi, w, h):
                    continue
                near = np.concatenate([uv, np.where(np.isfinite(uv[:, :1]), 1.0, 0.0)], axis=1)
                if any(same_person(q, near, self.settings.duplicate_fraction, min_common=3) for q in per_view[v]):
                    continue  # someone is there already (the association left them out)
                if self.views[v].start(images[v], frame, roi, near):
                    self.proposed += 1


__all__ = ["CameraPeople", "PeopleDetector", "PeopleSettings", "PersonFinder", "PersonLandmarks"]

"""One config model per stage, gathered in `PipelineConfig` (loadable from YAML)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar, Literal, get_args

import yaml
from pydantic import Field, ValidationError, field_validator, model_serializer, model_validator
from totalcapture.schemas.adam import AdamConfig
from totalcapture.schemas.base import StrictModel
from totalcapture.schemas.multiperson import AssociationConfig, TrackingConfig
from totalcapture.schemas.silhouettes import SilhouettesConfig, SilhouetteTermConfig
from totalcapture.schemas.triangulation import TriangulateConfig
from totalcapture.schemas.uncertainty import UncertaintyConfig


class DetectConfig(StrictModel):
    """The built-in 2D detector as a stage (`detect`): MediaPipe's person detector and Holistic's landmark models on
    the fitting cameras' images or videos, needing the [detect] extra (`pipeline.detect.people`; with
    `max_people: 1` MediaPipe Holistic on the whole image, `pipeline.detect.holistic`). Holistic's own option names
    where they are its options."""

    mode: Literal["auto", "always", "off"] = "auto"
    """auto: runs on a sequence whose fitting cameras have images or videos but that has no OpenPose files;
    always: also where OpenPose files exist (its detections replace them); off: never."""
    max_people: int = Field(8, ge=1, le=16)
    """People detected per image (the size of the stage's `detection` axis). 1: MediaPipe Holistic on the whole
    image, its one most prominent person (the detector before issue 25). More: every person, each followed by its
    own landmark pipeline (docs/people.md)."""
    min_detection_confidence: float = Field(0.5, ge=0.0, le=1.0)
    """Holistic's person detection threshold (max_people 1)."""
    person_score: float = Field(0.2, gt=0.0, le=1.0)
    """Score a person detection needs to start a track (max_people > 1): low, since a region without a person is
    refused by the landmark model's presence score (`min_tracking_confidence`), so a low threshold costs time, not
    false people."""
    min_tracking_confidence: float = Field(0.5, ge=0.0, le=1.0)
    """Pose presence the landmark model needs to report a person in a region (a tracked one, or a new one)."""
    refine_face_landmarks: bool = True
    """478-point face mesh with irises (the pupils of FACE_70)."""
    part_confidence: float = Field(0.8, gt=0.0, le=1.0)
    """Confidence given to hand and face points (Holistic gives none for them)."""
    tiles: bool = True
    """max_people > 1: also run the person detector on the two end squares of a landscape image (its 224-pixel
    input misses far-away people in the whole image)."""
    from_3d: bool = True
    """max_people > 1: associate the people of all views per frame and look for each 3D person in the views that
    missed it, at its projected body (the person detector misses people seen from behind or half hidden)."""
    mask_rounds: int = Field(1, ge=0, le=3)
    """max_people > 1: run the person detector again on the image with the people found painted over, up to this
    many times while it finds new people (a person next to a more prominent one; 0 saves about a third of the
    detector's time where people stand apart: docs/people.md)."""
    track_frames: int = Field(32, ge=1, le=4096)
    """The detector tracks each camera's people from frame to frame within runs of this many frames (fresh trackers
    at frame indices that are multiples of it): also the stage's block, so results do not depend on scheduling.
    1 = every image detected alone."""


class PeopleCountConfig(StrictModel):
    """How `ingest.max_people: auto` finds the number of people (a pre-pass before planning,
    `pipeline.stages.people_count.resolve_people`): the people of (a sample of) the frames are associated across views
    and tracked over time; a track is a participant when it has at least `min_views` views in at least
    `min_frame_fraction` of the frames; the count is the number of participants."""

    min_views: int = Field(3, ge=2)
    """Views a person needs in a frame to count there; a person seen by fewer (a bystander at the edge of two
    cameras) is reported, not fitted."""
    min_frame_fraction: float = Field(0.1, gt=0.0, le=1.0)
    """Fraction of the frames in which a track must have `min_views` views to be a participant."""
    max_people: int = Field(8, ge=1, le=16)
    """At most this many participants (the most supported kept, the others logged)."""
    max_frames: int = Field(300, ge=10)
    """The pre-pass reads at most this many frames, evenly spread over the sequence."""


class IngestConfig(StrictModel):
    """Reading a sequence from disk into `detections2d`."""

    require_all_views: bool = False
    """Fail a frame when a fitting camera has no OpenPose file for it (otherwise the view is treated as empty)."""
    max_people: int | Literal["auto"] = "auto"
    """People captured at once, the size of the person axis of every artifact. auto: the number of participants
    the association finds (`people`), resolved before planning into one of the numbers below (1 on a single-person
    sequence: exactly the single-person pipeline). 1: the most confident person of each view is read
    (single-person capture). More: every person of every view is read, the people of all views are grouped into 3D
    persons per frame (`association`) and linked over time by the `track` stage; a frame with more persons keeps
    the best supported (most views) and logs the others."""
    people: PeopleCountConfig = PeopleCountConfig()
    """How `max_people: auto` counts the people (not written out for a number)."""
    fit_min_views: int | None = Field(None, ge=2)
    """With max_people > 1: a person of a frame with fewer views is reported (`persons_few_views`) and left out of
    the slots, not fitted. Set by `auto` (to `people.min_views`); unset, every associated person is kept."""
    max_detections_per_view: int = Field(12, ge=1)
    """With max_people > 1: a view reporting more people keeps the most confident (mean body confidence), logged."""
    association: AssociationConfig = AssociationConfig()
    """Grouping the people of all views into 3D persons (used with max_people > 1)."""

    @field_validator("max_people")
    @classmethod
    def _people_range(cls, value):
        if value != "auto" and not 1 <= value <= 16:
            raise ValueError(f"max_people: expected auto or 1..16, got {value}")
        return value

    @model_serializer(mode="wrap")
    def _omit_unused(self, handler):
        """`people` only with auto, `fit_min_views` only when set: the configs (and cache keys) of a given number of
        people are those from before these settings."""
        data = handler(self)
        if isinstance(data, dict):
            if data.get("max_people") != "auto":
                data.pop("people", None)
            if data.get("fit_min_views", 0) is None:
                del data["fit_min_views"]
        return data

    @property
    def people_count(self) -> int:
        """max_people as a number: auto not yet resolved counts as 1 (what `plan` builds when called without
        `resolve_people`: the single-person pipeline)."""
        return 1 if self.max_people == "auto" else int(self.max_people)


class PointcloudConfig(StrictModel):
    """Reading multiview-stereo point clouds (`SEQ/ptclouds/ptcloud_<frame>.ply`)."""

    voxel_size: float = Field(0.01, gt=0.0)
    """Voxel-downsampling size, metres."""
    max_points: int = Field(40000, ge=100)
    """Points kept per frame after downsampling (a deterministic subsample beyond this)."""
    normal_radius: float = Field(0.03, gt=0.0)
    """Search radius (metres) for estimating normals of clouds that have none."""
    min_extent: float = Field(0.3, gt=0.0)
    """A person-sized cloud spans at least this much (metres, 5-95 percentile box diagonal)."""
    max_extent: float = Field(5.0, gt=0.0)
    """... and at most this much; outside the range the cloud is taken to be in the wrong units."""
    on_bad_cloud: Literal["fail", "empty"] = "empty"
    """A missing, empty or wrong-unit cloud: fail the frame, or store an empty cloud (ICP then skips the term)."""


BundledFitModel = Literal["frankenstein", "body_only"]
"""The bundled models a fit stage can fit (the one list of their names)."""
BUNDLED_FIT_MODELS: tuple[str, ...] = get_args(BundledFitModel)
FitModelName = Literal[BundledFitModel, "adam", "custom"]
"""A bundled model; "adam": the Adam model (paper §5) of `model_file`, a user's build (`totalcapture adam build`), or
the bundled asset without it; or "custom": a Frankenstein stitched from the user's licensed part files (`parts`)."""
PART_ROLES = ("body", "face", "hand_left", "hand_right")


class ModelPartFile(StrictModel):
    """One licensed part file (SMPL / SMPL+H for the body, FLAME for the face, MANO for the hands)."""

    path: Path
    """The .npz file (the public key layout: v_template, shapedirs, J_regressor, weights, kintree_table, f)."""
    sha256: str | None = Field(None, pattern=r"^[0-9a-f]{64}$")
    """Digest of the file's bytes. Left out, it is filled in when the config is loaded for a run (so the fit stages'
    cache keys follow the file's content); a run refuses a file whose content no longer matches."""


class ModelPartsConfig(StrictModel):
    """A Frankenstein from the user's part files (docs/architecture.md#models), all in the body's rest frame, metres.

    Each grafted part replaces the body vertices within `replace_distance` of its rest surface and hangs from its
    attach joint. The TOTAL_137 keypoints are transferred from the bundled ground-truth model by closest points on
    the stitched rest surface, so the parts should share its rest frame and pose (y up, z forward).
    """

    body: ModelPartFile
    face: ModelPartFile | None = None
    hand_left: ModelPartFile | None = None
    hand_right: ModelPartFile | None = None
    body_identity: int = Field(10, ge=0)
    """Body shape components kept (SMPL betas)."""
    face_identity: int = Field(100, ge=0)
    """FLAME shape components kept (the first columns of its shapedirs)."""
    face_expression: int = Field(50, ge=0)
    """FLAME expression components kept (the shapedirs columns after the shape ones)."""
    face_attach: str = "head"
    hand_left_attach: str = "left_wrist"
    hand_right_attach: str = "right_wrist"
    """Body joints the parts hang from (SMPL joint names; files with other joint counts name them joint_<j>)."""
    replace_distance: float = Field(0.01, gt=0)
    """Body vertices closer than this (metres) to a grafted part's rest surface are replaced by it."""

    def files(self) -> dict[str, ModelPartFile]:
        """Role -> file, for the parts given."""
        return {r: getattr(self, r) for r in PART_ROLES if getattr(self, r) is not None}


FACE_CONTOUR_SIGMA = 0.018
"""The jaw line's sigma in the keypoint and ICP sections, metres (3x `sigma_face`). Chosen on the dev seeds under
realistic noise (`totalcapture benchmark --split dev --noise realistic --config`, face keypoint error after
fit_icp_2): the Frankenstein 4.8 mm with the face's own 6 mm, 4.3 at 18 mm, 4.6 at 60 mm; the bundled Adam (jaw on
the hand-made landmarks) 4.7 and 4.5 mm. An Adam with learned jaw targets went from 5.5 to 5.9 mm."""


class FitWeightsConfig(StrictModel):
    """Sigmas of the fitting terms: each residual is divided by its sigma (metres, radians or unitless)."""

    sigma_body: float = Field(0.02, gt=0)
    """BODY_25 keypoint sigma, metres."""
    sigma_hand: float = Field(0.01, gt=0)
    """HAND_21 keypoint sigma, metres."""
    sigma_face: float = Field(0.006, gt=0)
    """FACE_70 keypoint sigma, metres."""
    sigma_face_contour: float = Field(0.006, gt=0)
    """Sigma of the FACE_70 jaw line (Jaw0..Jaw16), metres. A detector's jaw line is the face's silhouette contour,
    a different surface point in each view, so its triangulation lies off a model's fixed jaw landmarks (SMPLify-X
    leaves the contour out by default). The keypoint and ICP sections default to `FACE_CONTOUR_SIGMA`; an Adam built
    with `adam.targets.learn_contour` (jaw targets regressed from such detections) wants `sigma_face`'s value."""
    robust_scale: float = Field(0.05, gt=0)
    """Cauchy scale of the keypoint term, metres: residuals much larger count less."""
    sigma_face_px: float = Field(4.0, gt=0)
    """Sigma of a face detection matched in 2D (a face keypoint without a 3D point, in a view that sees the face's
    front: triangulate's `face_views`), pixels of a 1920-pixel-wide image (scaled by each view's width). The built-in
    detector's face keypoints lie a median 3-4 px from the simulator's within 20 degrees of the face's front at
    1080p (docs/accuracy.md)."""
    robust_face_px: float = Field(10.0, gt=0)
    """Cauchy scale of those 2D residuals, pixels of a 1920-pixel-wide image."""
    sigma_hand_px: float = Field(4.0, gt=0)
    """Sigma of a hand detection matched in 2D (a hand keypoint without a 3D point: triangulate's `hand_views`),
    pixels of a 1920-pixel-wide image. The built-in detector's hand keypoints lie a median 3.9-4.0 px from the
    simulator's at 1080p (docs/accuracy.md)."""
    robust_hand_px: float = Field(10.0, gt=0)
    """Cauchy scale of those 2D residuals, pixels of a 1920-pixel-wide image."""
    sigma_icp: float = Field(0.01, gt=0)
    """Point-to-plane sigma, metres."""
    icp_inside_weight: float = Field(1.0, gt=0, le=1)
    """Weight of a point-to-plane residual whose model vertex lies *inside* the cloud (behind its matched point along
    the point's outward normal): clothing and hair sit outside the body, so the body may stay under them while
    poking out through the cloud costs the full weight. 1 = symmetric ICP."""
    sigma_seam: float = Field(0.01, gt=0)
    """Seam sigma, metres (tighter seams bias the body shape: the hand parts have no shape of their own)."""
    sigma_identity: float = Field(1.0, gt=0)
    """Prior sigma of identity coefficients (1 = standard normal)."""
    sigma_expression: float = Field(1.0, gt=0)
    """Prior sigma of expression coefficients."""
    sigma_body_pose: float = Field(1.0, gt=0)
    """Prior sigma of body joint rotation-vector components, radians (zero mean)."""
    sigma_hand_pose: float = Field(1.0, gt=0)
    """Prior sigma of hand joint Euler angles, radians (zero mean)."""
    sigma_hand_scale: float = Field(0.05, gt=0)
    """Prior sigma of hand bone scales around 1."""


class _FitBase(StrictModel):
    model: FitModelName = "adam"
    """Model to fit: the bundled Adam (the default: under the built-in detector it fits body, surface and held-out
    silhouettes better than the Frankenstein, docs/accuracy.md), the Frankenstein, the body-only baseline (paper
    Table 1 "SMPL"), or "custom" (a Frankenstein from `parts`). Same in every fit stage. An Adam build
    (`adam.build`) fits `adam.model` (the Frankenstein) unless a fit section names a model."""
    parts: ModelPartsConfig | None = None
    """The part files of `model: custom` (nothing otherwise)."""
    model_file: ModelPartFile | None = None
    """The Adam file of `model: adam` (a build of `totalcapture adam build`); left out, the bundled Adam asset. Not
    written out when unset (configs and cache keys of the other models are unchanged by the field)."""
    max_iterations: int = Field(30, ge=1, le=500)
    """Levenberg-Marquardt iterations per solve."""
    ftol: float = Field(1e-5, gt=0)
    """Stop when the relative cost decrease of an accepted step falls below this."""

    model_weights: ClassVar[dict[str, dict[str, float]]] = {}
    """Model -> the sigmas of this section's `weights` that default otherwise for that model."""

    @classmethod
    def weight_defaults(cls, model: str) -> dict[str, float]:
        """This section's default `weights` for `model`."""
        return {**cls.model_fields["weights"].default.model_dump(), **cls.model_weights.get(model, {})}

    @model_validator(mode="before")
    @classmethod
    def _weights_over_section_defaults(cls, data):
        """A partial `weights:` mapping changes only the sigmas it names: the others keep this section's defaults
        for its model (fit_icp and flow default to other sigmas than FitWeightsConfig's own; Adam to others again)."""
        if "weights" not in cls.model_fields or not isinstance(data, dict):
            return data
        weights = data.get("weights", {})
        model = data.get("model", cls.model_fields["model"].default)
        if not isinstance(weights, dict) or ("weights" not in data and model not in cls.model_weights):
            return data
        return {**data, "weights": {**cls.weight_defaults(model), **weights}}

    @model_validator(mode="after")
    def _parts_iff_custom(self):
        if (self.model == "custom") != (self.parts is not None):
            raise ValueError(
                f"model {self.model!r} with parts {'set' if self.parts is not None else 'unset'}: `parts` (the part "
                "files) goes with `model: custom` and only with it"
            )
        if self.model_file is not None and self.model != "adam":
            raise ValueError(
                f"model {self.model!r} with model_file {str(self.model_file.path)!r}: `model_file` (an Adam build) goes "
                "with `model: adam` only"
            )
        return self

    @model_serializer(mode="wrap")
    def _omit_unset_model_file(self, handler):
        data = handler(self)
        if isinstance(data, dict) and data.get("model_file", 0) is None:
            del data["model_file"]
        return data


class FitTorsoConfig(_FitBase):
    """Phase 1: shoulders and hips only, global rotation and translation, from a closed-form start."""

    weights: FitWeightsConfig = FitWeightsConfig()
    max_iterations: int = Field(15, ge=1, le=500)


class FitKeypointsConfig(_FitBase):
    """Phase 2: every keypoint, every parameter, weak priors."""

    weights: FitWeightsConfig = FitWeightsConfig(sigma_face_contour=FACE_CONTOUR_SIGMA)
    ftol: float = Field(1e-3, gt=0)
    """Stop when the relative cost decrease of an accepted step falls below this. From the torso's pose the solve
    creeps (each Gauss-Newton step overshoots along the limbs' rotations): on the demo, without `limb_start`, 1e-3
    takes 17.4 LM iterations a frame against 25.6 at 1e-4 and 21.9 at 3e-4, with body / hands / face errors 7.49 /
    2.62 / 0.76 mm against 7.49 / 2.64 / 0.76 (the later stages start from this fit)."""
    robust_rounds: int = Field(2, ge=1, le=10)
    """Solves with re-computed robust weights."""
    limb_start: bool = True
    """Before solving, turn each limb joint so that its bones point at the triangulated keypoints (closed form,
    `tasks.capture.limb_start`): on the demo 9.9 LM iterations a frame instead of 17.4, 40 % of the phase's
    time, body / hands errors +0.02 mm at this stage (the later stages start from it)."""


class FitIcpConfig(_FitBase):
    """Phase 3 (run twice): keypoints + point-to-plane ICP to the cloud + seams + priors."""

    weights: FitWeightsConfig = FitWeightsConfig(
        sigma_identity=0.5, sigma_icp=0.02, icp_inside_weight=0.3, sigma_face_contour=FACE_CONTOUR_SIGMA
    )
    """Looser ICP than FitWeightsConfig's, and asymmetric: the body may sit 1/0.3 times more freely under the cloud
    (clothing) than outside it. Chosen on the dev seed (demo sample): with symmetric ICP, fit_icp_2's body keypoint
    error was 30 % above fit_keypoints'; at 0.3 it is 15 % below, at 0.7 mm more area-weighted surface error.
    With `model: adam` the ICP is symmetric and the shape prior a standard normal (`model_weights`)."""
    model_weights: ClassVar[dict[str, dict[str, float]]] = {
        "adam": {"icp_inside_weight": 1.0, "sigma_identity": 1.0, "sigma_hand": 0.007}
    }
    """Adam's shape space holds clothing and hair (paper §5.2-5.3), so its surface belongs on the cloud from both
    sides, and its components are scaled to the population's standard deviations, so a standard normal is their
    prior. On 2 held-out dev subjects of the previous bundled build (`benchmarks/bench_table1.py --adam assets/adam.npz
    --held-out 8`, the first two), silhouette IoU 0.903 -> 0.931 (symmetric) -> 0.934 (and sigma 1).
    The hands' sigma 0.007 (0.01): the cloud holds little of a hand, so its keypoints decide it. Dev seeds, `flow_3`,
    hands mm: the built-in detector at 1080p 12.31 -> 12.16 (seeds 101-103) and 10.81 -> 10.61 (104-106), the noise
    models 5.84 -> 4.97 (legacy) and 6.95 -> 6.39 (realistic); body within 0.05 mm, surface within 0.03 mm; 0.005
    and 0.014 were worse under the detector (docs/accuracy.md)."""
    max_iterations: int = Field(30, ge=1, le=500)
    ftol: float = Field(1e-4, gt=0)
    """Stop when the relative cost decrease of an accepted step falls below this. The solves start from the
    previous fit; past a relative decrease of 1e-4 the ICP steps slide the body along the cloud by fractions of a
    millimetre (1e-5 took about twice the iterations; docs/speed.md)."""
    max_distance: float = Field(0.05, gt=0)
    """Correspondences farther than this (metres) are dropped."""
    max_normal_angle_deg: float = Field(45.0, gt=0, le=180)
    """Correspondences whose normals differ by more than this are dropped."""
    max_vertices: int = Field(2500, ge=10)
    """Model vertices used by ICP (an even subset of the body part; hands and face are masked out)."""
    min_matches: int = Field(200, ge=0)
    """With fewer correspondences the ICP term is skipped for the frame (keypoints, seams and priors only)."""
    silhouette: SilhouetteTermConfig = SilhouetteTermConfig()
    """The silhouette term, where the `silhouettes` stage ran (by default on sequences without clouds). Not
    written out at its defaults (configs and cache keys of sections that leave it alone are unchanged)."""

    @model_serializer(mode="wrap")
    def _omit_unset_model_file(self, handler):
        data = handler(self)
        if isinstance(data, dict):
            if data.get("model_file", 0) is None:
                del data["model_file"]
            if self.silhouette == SilhouetteTermConfig():
                data.pop("silhouette", None)
        return data


class IdentityConfig(FitIcpConfig):
    """The sequence identity (a reduction after `fit_keypoints`): one body shape, face identity and set of hand
    bone scales per person and sequence, fitted jointly over key frames; later stages keep it fixed."""

    mode: Literal["sequence", "per_frame"] = "sequence"
    """`sequence`: the later stages hold the identity fixed at the joint estimate; `per_frame`: they fit it per frame
    (the behaviour before the sequence identity, kept for comparison)."""
    key_frames: int = Field(8, ge=1, le=64)
    """Frames in the joint fit (the best-triangulated frame of each of this many equal runs of time)."""
    use_cloud: bool = True
    """Include the ICP term (each key frame's point cloud) in the joint fit."""
    rounds: int = Field(2, ge=1, le=5)
    """Joint solves, each with fresh ICP correspondences and robust weights."""


class FlowConfig(FitIcpConfig):
    """The optical-flow propagation passes (paper §5.4; `flow_1`..`flow_3`): each vertex of the previous pass's fits
    at t-1 and t+1 is moved into frame t by dense optical flow in every fitting view where it is visible, the moved
    2D positions are triangulated, and the model is re-fitted at t with them as extra targets."""

    ftol: float = Field(1e-3, gt=0)
    """Stop when the relative cost decrease of an accepted step falls below this. A pass starts from the previous
    pass's fit, so the first step does most of the work: on the demo (frames 8-51) 1e-3 takes 3.0 / 2.0 / 2.0 LM
    iterations per frame in the three passes against 4.1 / 3.1 / 2.9 at 1e-5, with flow_3's keypoint and
    acceleration errors the same to 0.01 % (one iteration: hands' acceleration error +2.8 %)."""
    method: Literal["dis", "farneback"] = "dis"
    """OpenCV dense flow: DIS (fast, preset `dis_preset`) or Farnebäck."""
    dis_preset: Literal["ultrafast", "fast", "medium"] = "ultrafast"
    """DIS preset: on the demo sample ultrafast moves visible vertices with a median end-point error of 0.16 px
    (medium: 0.15 px) at a ninth of the time (`benchmarks/bench_flow.py`)."""
    max_flow_vertices: int = Field(1500, ge=10)
    """Vertices propagated (an even subset of the whole mesh, body, hands and face)."""
    crop_margin_px: int = Field(24, ge=0)
    """Margin around the projected meshes of both frames: flow is computed on that crop only."""
    crop_grid_px: int = Field(1, ge=1)
    """The crop's edges are moved out to multiples of this many pixels. The passes move a mesh by a pixel or so, so
    the crops of a pair of frames mostly stay the same from pass to pass and the later passes find the first pass's
    flows (cached per process, `stages.temporal.FLOW_CACHE_BYTES`): on the demo the three passes ask for the flows of
    5664 crops and compute 1307 of them at 1 (the exact box), 978 at 16, whose crops are a few percent larger
    (flow_2 and flow_3 about 5 % faster; the hands' keypoint error +0.5 % on frames 8-51, so 1 stays the default)."""
    fb_threshold_px: float = Field(2.0, gt=0)
    """Forward-backward consistency threshold at the reference diagonal (scaled by each image's diagonal)."""
    reference_diagonal_px: float = Field(2202.9, gt=0)
    """Image diagonal the pixel thresholds are given at (1920 x 1080)."""
    inlier_threshold_px: float = Field(8.0, gt=0)
    """Triangulation inlier threshold of the propagated 2D positions at the reference diagonal."""
    min_views: int = Field(2, ge=2)
    """Views a propagated vertex needs (after the consistency check and the triangulation's outlier rejection)."""
    visibility_tolerance_m: float = Field(0.01, gt=0)
    """A vertex is visible in a view when the first hit of the ray towards it is within this of the vertex."""
    sigma_vertex: float = Field(0.01, gt=0)
    """Metres: one standard deviation of a propagated vertex target."""
    vertex_robust_scale: float = Field(0.03, gt=0)
    """Cauchy scale (metres) of the propagated-vertex residuals."""
    own_weight: float = Field(1.0, ge=0)
    """Confidence of the vertex's own position in the previous pass (the third candidate of the paper)."""
    robust_rounds: int = Field(1, ge=1, le=5)
    """Solves per frame; the Cauchy weights of the first come from the previous pass's fit (a filled frame, which
    starts from its neighbours, always gets a second)."""
    max_frame_gap: int = Field(1, ge=1)
    """Neighbours more than this many frame numbers away are not used (a stencil never silently spans a gap)."""
    fill_missing: bool = True
    """A frame without a fit in the previous pass (e.g. no detections) is fitted from its propagated neighbours."""


class EngineConfig(StrictModel):
    """How the engine lays work out (never part of a cache key: results do not depend on it)."""

    block_frames: dict[str, int] = {}
    """Stage name -> frames per block (one task and one shard file per array per block), overriding the stage's
    declared default. Fixed when a stage instance is created: an existing instance keeps its layout."""
    min_blocks: int = Field(default=8, ge=1)
    """A sequence is split into at least this many blocks per stage (short sequences get smaller blocks, so that
    every worker has work)."""
    store_derived: list[str] = []
    """Stages whose derived outputs are stored too (`Stage.derived`): the fit stages' `vertices` (146 KB per frame
    and person; otherwise recomputed from the stored parameters when read: a model forward, milliseconds) and the
    `pointcloud` stage's points and normals (otherwise prepared again from the sequence's cloud file when read:
    ~15 ms per frame, ~90 ms when normals are estimated). Fixed when a stage instance is created."""

    @field_validator("block_frames")
    @classmethod
    def _positive_blocks(cls, value: dict[str, int]) -> dict[str, int]:
        bad = {k: v for k, v in value.items() if v < 1}
        if bad:
            raise ValueError(f"block_frames must be >= 1 frame per block, got {bad}")
        return value


FIT_STAGES = ("fit_torso", "fit_keypoints", "identity", "fit_icp", "flow")
"""The config sections that fit a model (they must agree on it)."""


class PipelineConfig(StrictModel):
    """Every stage's config; each stage receives only its own section."""

    detect: DetectConfig = DetectConfig()
    """The built-in detector (a sequence without OpenPose files)."""
    ingest: IngestConfig = IngestConfig()
    triangulate: TriangulateConfig = TriangulateConfig()
    uncertainty: UncertaintyConfig = UncertaintyConfig()
    """How sure each triangulated keypoint is (stage `uncertainty`)."""
    pointcloud: PointcloudConfig = PointcloudConfig()
    silhouettes: SilhouettesConfig = SilhouettesConfig()
    """Person masks per fitting view (stage `silhouettes`; by default on sequences without point clouds)."""
    fit_torso: FitTorsoConfig = FitTorsoConfig()
    fit_keypoints: FitKeypointsConfig = FitKeypointsConfig()
    fit_icp: FitIcpConfig = FitIcpConfig()
    identity: IdentityConfig = IdentityConfig()
    flow: FlowConfig = FlowConfig()
    track: TrackingConfig = TrackingConfig(max_people=1)
    """Linking the persons of successive frames (runs with `ingest.max_people` > 1); its `max_people` is
    `ingest.max_people` unless given (then they must agree; with auto, leave it out)."""
    adam: AdamConfig = AdamConfig()
    """Building Adam over a dataset (paper §5; stages `adam_*`, off unless `build: true`)."""
    engine: EngineConfig = EngineConfig()
    """Frame blocks and what is stored (layout only; no stage reads it)."""

    @property
    def max_people(self) -> int:
        """Size of the person axis of every artifact (`ingest.max_people`; auto not resolved: 1)."""
        return self.ingest.people_count

    @property
    def people_resolved(self) -> bool:
        """Whether `ingest.max_people` is a number (auto resolved, or given)."""
        return self.ingest.max_people != "auto"

    def with_people(self, people: int, fit_min_views: int | None = None) -> PipelineConfig:
        """`ingest.max_people: auto` resolved to `people` (and `track.max_people` with it); with several people,
        `fit_min_views` leaves persons with fewer views out of the slots. One person gives exactly the config of
        `max_people: 1` (the same cache keys)."""
        data = self.model_dump(mode="json")
        data["ingest"]["max_people"] = int(people)
        data["ingest"].pop("people", None)
        data["ingest"].pop("fit_min_views", None)
        if people > 1 and fit_min_views is not None:
            data["ingest"]["fit_min_views"] = int(fit_min_views)
        data["track"]["max_people"] = int(people)
        return PipelineConfig.model_validate(data)

    @model_validator(mode="before")
    @classmethod
    def _inherit_model(cls, data):
        """`identity` and `flow` fit the model the other fit sections name, unless they name one themselves (so a
        config written before those stages existed keeps working); `track` tracks `ingest.max_people` people."""
        if not isinstance(data, dict):
            return data
        ingest = data.get("ingest")
        people = ingest.get("max_people") if isinstance(ingest, dict) else getattr(ingest, "max_people", None)
        track = data.get("track")
        if people == "auto":
            people = None  # resolved before planning (`with_people`), track's with it
        if people is not None and (track is None or (isinstance(track, dict) and "max_people" not in track)):
            data = dict(data)
            data["track"] = {**(track or {}), "max_people": people}
        adam = data.get("adam")
        if (adam.get("build") if isinstance(adam, dict) else getattr(adam, "build", False)) and not any(
            isinstance(data.get(s), dict) and "model" in data[s] for s in FIT_STAGES
        ):
            # an Adam build learns from the fits of `adam.model` (the Frankenstein): the fit stages fit it unless
            # the config names a model for them
            built_from = adam.get("model", "frankenstein") if isinstance(adam, dict) else adam.model
            data = dict(data)
            for section in FIT_STAGES:
                own = data.get(section)
                if own is None or isinstance(own, dict):
                    data[section] = {**(own or {}), "model": built_from}
        source = next(
            (
                data[s]
                for s in ("fit_icp", "fit_keypoints", "fit_torso")
                if isinstance(data.get(s), dict) and "model" in data[s]
            ),
            None,
        )
        if source is None:
            return data
        data = dict(data)
        for section in ("identity", "flow"):
            own = data.get(section)
            own = dict(own) if isinstance(own, dict) else ({} if own is None else own)
            if isinstance(own, dict) and "model" not in own:
                own["model"] = source["model"]
                for field in ("parts", "model_file"):
                    if field in source and field not in own:
                        own[field] = source[field]
                data[section] = own
        return data

    @model_validator(mode="after")
    def _check(self) -> PipelineConfig:
        if self.ingest.max_people == "auto":
            if self.track.max_people != 1:
                raise ValueError(
                    f"track.max_people ({self.track.max_people}) with ingest.max_people auto: leave it out (it is "
                    "the number of people found)"
                )
        elif self.track.max_people != self.ingest.max_people:
            raise ValueError(
                f"track.max_people ({self.track.max_people}) must equal ingest.max_people ({self.ingest.max_people}) "
                "(or be left out)"
            )
        models = {s: getattr(self, s).model for s in FIT_STAGES}
        if len(set(models.values())) > 1:
            raise ValueError(
                f"every fit stage must fit the same model, got {models}; set `model:` to one value in all of them "
                "(or use `totalcapture run --model NAME`)"
            )
        parts = {s: getattr(self, s).parts for s in FIT_STAGES}
        if len({p.model_dump_json() if p else None for p in parts.values()}) > 1:
            raise ValueError(
                "every fit stage must fit the same parts; give `parts:` the same files in all of them "
                "(or use `totalcapture run --model-parts ...`)"
            )
        files = {s: getattr(self, s).model_file for s in FIT_STAGES}
        if len({f.model_dump_json() if f else None for f in files.values()}) > 1:
            raise ValueError(
                "every fit stage must fit the same Adam file; give `model_file:` the same path in all of them "
                "(or use `totalcapture run --model-file ...`)"
            )
        return self

    @model_validator(mode="after")
    def _check_adam(self) -> PipelineConfig:
        if self.adam.build and self.adam.model != self.fit_icp.model:
            raise ValueError(
                f"adam.model ({self.adam.model}) must be the fit stages' model ({self.fit_icp.model}) when adam.build "
                f"is on: the build reads their meshes (fit it: `--model {self.adam.model}`, or `model:` in every fit "
                "section)"
            )
        return self

    def _with_fit_model(self, model: str, parts: dict | None = None, model_file: dict | None = None) -> PipelineConfig:
        """Every fit stage switched to `model` (with its `parts` / `model_file`). A sigma whose default depends on
        the model (`model_weights`) and that was left at the old model's default takes the new model's."""
        data = self.model_dump(mode="json")
        for s in FIT_STAGES:
            section = type(getattr(self, s))
            old, new = section.weight_defaults(data[s]["model"]), section.weight_defaults(model)
            data[s]["weights"] = {k: new[k] if k in old and v == old[k] else v for k, v in data[s]["weights"].items()}
            data[s]["model"] = model
            data[s]["parts"] = parts
            data[s].pop("model_file", None)
            if model_file is not None:
                data[s]["model_file"] = model_file
        return PipelineConfig.model_validate(data)

    def with_model(self, model: str) -> PipelineConfig:
        """The same config fitting the bundled `model` in every fit stage."""
        return self._with_fit_model(model)

    def with_model_file(self, path: str | Path, sha256: str | None = None) -> PipelineConfig:
        """The same config fitting the Adam model of the file `path` (a user's build) in every fit stage."""
        return self._with_fit_model("adam", model_file={"path": str(path), "sha256": sha256})

    def with_parts(self, parts: ModelPartsConfig) -> PipelineConfig:
        """The same config fitting a Frankenstein from `parts` in every fit stage."""
        return self._with_fit_model("custom", parts=parts.model_dump(mode="json"))

    @classmethod
    def from_yaml(cls, path: str | Path) -> PipelineConfig:
        """Load a config file; errors name the file and the offending field."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config file ({exc.strerror or exc})") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{path}: config file is not UTF-8 text (byte offset {exc.start})") from None
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of stage name -> settings, got {type(data).__name__}")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"{path}: invalid config:\n{format_validation_error(exc)}") from exc

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


class ConfigError(ValueError):
    """A config file or value is invalid."""


def format_validation_error(exc: ValidationError) -> str:
    """One line per problem: dotted field path, message, offending input."""
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        lines.append(f"  {loc}: {err['msg']} (got {err.get('input')!r})")
    return "\n".join(lines)

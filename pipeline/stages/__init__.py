"""The stage table: every stage declared once, here: name, task function, inputs, outputs (dims, dtype,
description), config section, version, block. Adapters live in one module per stage family (they only reshape;
compute lives in `totalcapture.tasks`). `data_manifest.yaml`'s `artifacts` are generated from this table
(`totalcapture stages --write-manifest`); `totalcapture stages` prints it. See docs/architecture.md#stages.
"""

from __future__ import annotations

from totalcapture.pipeline.engine.graph import Input, Stage, output
from totalcapture.pipeline.io.detector_offsets import detector_offsets_key
from totalcapture.pipeline.stages.adam import (
    _delta_sizes,
    _shape_sizes,
    _targets_sizes,
    adam_active,
    delta_frame,
    shape_reduce,
    summarize_delta,
    summarize_shape,
    summarize_targets,
    targets_reduce,
)
from totalcapture.pipeline.stages.detect import (
    DetectState,
    _detect_sizes,
    detect_active_for,
    detect_block,
    detect_files,
    detect_frame,
)
from totalcapture.pipeline.stages.fit import (
    _fit_sizes,
    derive_vertices,
    fit_icp_frame,
    fit_keypoints_frame,
    fit_torso_frame,
    models_key,
    summarize_fit,
)
from totalcapture.pipeline.stages.identity import _identity_sizes, identity_reduce, summarize_identity
from totalcapture.pipeline.stages.joint_uncertainty import (
    _joint_uncertainty_sizes,
    joint_uncertainty_frame,
    summarize_joint_uncertainty,
)
from totalcapture.pipeline.stages.people import _track_sizes, summarize_track, track_active, track_reduce
from totalcapture.pipeline.stages.silhouettes import (
    _silhouette_sizes,
    silhouettes_active_for,
    silhouettes_files,
    silhouettes_frame,
    summarize_silhouettes,
)
from totalcapture.pipeline.stages.sources import (
    _ingest_sizes,
    _pointcloud_sizes,
    derive_cloud,
    ingest_files,
    ingest_frame,
    pointcloud_files,
    pointcloud_frame,
)
from totalcapture.pipeline.stages.temporal import _flow_sizes, flow_frame, summarize_flow
from totalcapture.pipeline.stages.triangulate import _triangulate_sizes, summarize_triangulation, triangulate_frame
from totalcapture.pipeline.stages.uncertainty import summarize_uncertainty, uncertainty_frame

CHEAP_BLOCK = 64
"""Frames per block of the stages that cost milliseconds per frame (the engine's cost per task is a few ms:
`benchmarks/bench_scale.py`)."""
FIT_BLOCK = 16
"""Frames per block of the fits (about a second per frame: a block is tens of seconds of work, so the graph of a
long sequence stays small; a short sequence gets smaller blocks through `engine.min_blocks`)."""

FIT_ARRAYS = {
    "params": output("frame person param", "float64", "packed model parameters (BodyModel.param_slices order)"),
    "vertices": output("frame person vertex xyz", "float32", "posed output vertices, metres, world frame"),
    "keypoints": output(
        "frame person keypoint xyz",
        "float32",
        "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)",
    ),
    "costs": output(
        "frame person term",
        "float32",
        "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas",
    ),
    "iterations": output("frame person", "int16", "Levenberg-Marquardt iterations"),
    "icp_matches": output("frame person", "int32", "ICP correspondences in the last solve (0 = no ICP term)"),
}
"""What every fit writes: fit_torso, fit_keypoints, fit_icp_1/2 and (with `FLOW_ARRAYS`) flow_1..3."""
FLOW_ARRAYS = {
    "propagated": output(
        "frame person candidate flow_vertex xyz",
        "float32",
        "vertices of the previous pass at t-1 and t+1 moved into frame t by optical flow and triangulated, metres; NaN = not propagated",
    ),
    "support": output(
        "frame person candidate flow_vertex",
        "int16",
        "views whose consistent flow supports each propagated vertex (0 = none)",
    ),
    "filled": output(
        "frame person",
        "int8",
        "1 = the previous pass had no fit here (e.g. missing detections); filled from the propagated neighbours",
    ),
}
"""What a flow pass writes besides `FIT_ARRAYS`."""


def fit_stage(
    name: str,
    func,
    inputs: dict[str, Input],
    config_section: str,
    version: str,
    description: str,
    outputs: dict | None = None,
    **kw,
) -> Stage:
    """A stage of the fit family: per-frame model parameters (vertices derived from them), keypoints exported."""
    return Stage(
        name=name,
        func=func,
        inputs=inputs,
        outputs=outputs or FIT_ARRAYS,
        config_section=config_section,
        version=version,
        key_extra=models_key,
        keypoints_artifact="keypoints",
        dim_sizes=kw.pop("dim_sizes", _fit_sizes),
        summarize=kw.pop("summarize", summarize_fit),
        block=FIT_BLOCK,
        derived=("vertices",),
        derive=derive_vertices,
        description=description,
        **kw,
    )


def fit_icp_stage(name: str, after: str, description: str) -> Stage:
    """Phase 3: ICP to the point cloud, starting from stage `after`'s parameters."""
    inputs = {
        "keypoints3d": Input("triangulate.keypoints3d"),
        "params": Input(f"{after}.params"),
        "points": Input("pointcloud.points"),
        "normals": Input("pointcloud.normals"),
        "count": Input("pointcloud.count"),
        "identity": Input("identity.params"),
        "identity_fixed": Input("identity.fixed"),
        "identity_track": Input("identity.track_id"),
        "track_id": Input("track.track_id"),
        "track_frames": Input("track.frames"),
        "frame": Input("context.frame"),
        "masks": Input("silhouettes.masks"),
        "cameras": Input("context.cameras"),
        "face_views": Input("triangulate.face_views"),
        "detected": Input("detect.people_count", optional=True),
    }
    return fit_stage(name, fit_icp_frame, inputs, "fit_icp", "14", description)


def flow_stage(name: str, after: str, description: str) -> Stage:
    """An optical-flow propagation pass (paper §5.4: three): stage `after`'s meshes at t-1 and t+1 moved by flow
    into frame t and re-fitted; a pass after another flow pass also reads which frames that one filled."""
    inputs = {
        "params": Input(f"{after}.params", (-1, 0, 1), optional=True),
        "vertices": Input(f"{after}.vertices", (-1, 0, 1), optional=True),
        "keypoints3d": Input("triangulate.keypoints3d", optional=True),
        "identity": Input("identity.params", optional=True),
        "identity_fixed": Input("identity.fixed", optional=True),
        "identity_track": Input("identity.track_id", optional=True),
        "track_id": Input("track.track_id"),
        "track_frames": Input("track.frames"),
        "points": Input("pointcloud.points", optional=True),
        "normals": Input("pointcloud.normals", optional=True),
        "count": Input("pointcloud.count", optional=True),
        "manifest": Input("context.manifest"),
        "frame": Input("context.frame"),
        "face_views": Input("triangulate.face_views", optional=True),
        "detected": Input("detect.people_count", optional=True),
    }
    if after.startswith("flow_"):
        inputs["filled_before"] = Input(f"{after}.filled", optional=True)
    outputs = {**FIT_ARRAYS, **FLOW_ARRAYS}
    return fit_stage(
        name, flow_frame, inputs, "flow", "13", description, outputs, dim_sizes=_flow_sizes, summarize=summarize_flow
    )


STAGES: list[Stage] = [
    Stage(
        name="detect",
        func=detect_frame,
        inputs={"manifest": Input("context.manifest"), "frame": Input("context.frame")},
        outputs={
            "keypoints2d": output(
                "frame view person keypoint xyc",
                "float32",
                "the built-in detector's (MediaPipe) BODY_25 + HAND_21 x 2 + FACE_70 keypoints of every person of the fitting cameras (person: a view's people, detect.max_people of them), pixels (distorted image), confidence; NaN,NaN,0 = missing (and padding)",
            ),
            "person_id": output(
                "frame view person",
                "int32",
                "the per-camera track of each detection (the OpenPose person_id); -1 = padding",
            ),
            "people_count": output(
                "frame view", "int16", "people detected, -1 no image (past the video's end, or unreadable)"
            ),
        },
        config_section="detect",
        version="2",
        files=detect_files,
        dim_sizes=_detect_sizes,
        active_for=detect_active_for,
        block_state=DetectState,
        block_of=detect_block,
        description="the built-in 2D detector (MediaPipe, every person) on a sequence without OpenPose files",
    ),
    Stage(
        name="ingest",
        func=ingest_frame,
        inputs={
            "manifest": Input("context.manifest"),
            "frame": Input("context.frame"),
            "detected": Input("detect.keypoints2d", optional=True),
            "detected_people": Input("detect.people_count", optional=True),
        },
        outputs={
            "detections2d": output(
                "frame person view keypoint xyc",
                "float32",
                "OpenPose 2D detections of the fitting cameras, pixels (distorted image), confidence; NaN,NaN,0 = missing",
            ),
            "people_count": output("frame view", "int16", "number of people OpenPose reported per view (-1 = no file)"),
            "body3d": output(
                "frame person keypoint xyz",
                "float32",
                "coarse body keypoints of each person from the association (max_people > 1), metres, world; NaN otherwise (and for non-body keypoints)",
            ),
            "person_views": output(
                "frame person", "int16", "views in which each person has a detection (0 = empty slot)"
            ),
            "persons_found": output(
                "frame", "int16", "3D persons the association found (max_people > 1; -1 = association not run)"
            ),
            "persons_dropped": output(
                "frame", "int16", "persons beyond max_people, the least supported, left out (logged)"
            ),
            "detections_ignored": output(
                "frame", "int16", "detections with keypoints but too few confident body keypoints, ignored"
            ),
            "detections_unassigned": output(
                "frame", "int16", "usable detections that belong to no person (false detections, unverifiable views)"
            ),
            "hands_dropped": output(
                "frame",
                "int16",
                "hands dropped because their wrist disagrees with the body's (a hand of another person)",
            ),
            "persons_few_views": output(
                "frame",
                "int16",
                "persons seen by fewer than ingest.fit_min_views views (bystanders): reported, not fitted",
            ),
        },
        config_section="ingest",
        version="2",
        files=ingest_files,
        dim_sizes=_ingest_sizes,
        block=CHEAP_BLOCK,
        description="OpenPose detections of the fitting cameras (several people: associated across views)",
    ),
    Stage(
        name="track",
        func=track_reduce,
        inputs={
            "body3d": Input("ingest.body3d"),
            "person_views": Input("ingest.person_views"),
            "manifest": Input("context.manifest"),
            "detections2d": Input("ingest.detections2d", lazy=True),
            "cameras": Input("context.cameras"),
        },
        outputs={
            "frames": output("seq_frame", "int32", "frame number of each row of the other track arrays"),
            "source": output(
                "seq_frame person",
                "int16",
                "the ingest person (association order) in each track slot per frame; -1 = none (free slot, coasting track)",
            ),
            "track_id": output(
                "seq_frame person",
                "int32",
                "identity of the track in each slot per frame (0.. in order of first appearance); -1 where source is -1",
            ),
            "new_ids": output("seq_frame", "int16", "identities started per frame"),
            "ended_early": output(
                "seq_frame",
                "int16",
                "tracks ended per frame to make room for a new person (their identity not kept, logged)",
            ),
            "merged_with": output(
                "seq_frame person",
                "int16",
                "the slot whose person this slot's unobserved track merged into per frame (two people seen as one, logged); -1 = none",
            ),
            "split_with": output(
                "seq_frame person",
                "int16",
                "the slot whose ingest person this slot shares per frame (a merge undone: each takes the views nearest its prediction, logged); -1 = none",
            ),
            "source_views": output(
                "seq_frame person view",
                "int8",
                "1 where the slot uses its source person's detection of the view; 0 where a split gave the view to the other slot",
            ),
        },
        config_section="track",
        version="4",
        kind="reduction",
        dim_sizes=_track_sizes,
        summarize=summarize_track,
        active=track_active,
        description="identities over time: the persons of successive frames linked into tracks (max_people > 1)",
    ),
    Stage(
        name="triangulate",
        func=triangulate_frame,
        inputs={
            "detections2d": Input("ingest.detections2d"),
            "cameras": Input("context.cameras"),
            "frame": Input("context.frame"),
            "track_source": Input("track.source"),
            "track_frames": Input("track.frames"),
            "track_views": Input("track.source_views"),
            "detected": Input("detect.people_count", optional=True),
        },
        outputs={
            "keypoints3d": output(
                "frame person keypoint xyzc",
                "float32",
                "triangulated keypoints (TOTAL_137 layout), metres, world frame, plus confidence; NaN = unsupported; the built-in detector's hands (and face, if configured) without its learned offsets (triangulate.detector_offsets)",
            ),
            "inlier_views": output("frame person keypoint", "int16", "number of inlier views per keypoint"),
            "reprojection_error": output(
                "frame person keypoint",
                "float32",
                "mean reprojection error over the inlier views, pixels; NaN = unsupported",
            ),
            "face_views": output(
                "frame person view keypoint xyc",
                "float32",
                "the face and hand detections the fits match in 2D: face keypoints without a 3D point in the views that see the face's front, hand keypoints without one in the views whose hand hangs from the body's wrist; pixels (distorted image), confidence; NaN elsewhere",
            ),
        },
        config_section="triangulate",
        version="12",
        key_extra=detector_offsets_key,
        keypoints_artifact="keypoints3d",
        dim_sizes=_triangulate_sizes,
        block=CHEAP_BLOCK,
        summarize=summarize_triangulation,
        description="RANSAC + weighted DLT + Gauss-Newton triangulation",
    ),
    Stage(
        name="uncertainty",
        func=uncertainty_frame,
        inputs={
            "keypoints3d": Input("triangulate.keypoints3d", (-1, 0, 1), optional=True),
            "detections2d": Input("ingest.detections2d"),
            "reprojection_error": Input("triangulate.reprojection_error"),
            "cameras": Input("context.cameras"),
            "frame": Input("context.frame"),
            "track_source": Input("track.source"),
            "track_frames": Input("track.frames"),
            "track_views": Input("track.source_views"),
        },
        outputs={
            "sigma": output(
                "frame person keypoint",
                "float32",
                "expected RMS 3D error of each triangulated keypoint, "
                "propagated from the detections' noise through the supporting views, metres; NaN = not "
                "triangulated",
            ),
            "views": output("frame person keypoint", "int16", "views whose detection supports the point"),
            "jitter": output(
                "frame person keypoint",
                "float32",
                "distance of the keypoint from the midpoint of its "
                "neighbours in time (half the second difference), metres; NaN at the ends / gaps",
            ),
        },
        config_section="uncertainty",
        version="1",
        dim_sizes=_triangulate_sizes,
        block=CHEAP_BLOCK,
        summarize=summarize_uncertainty,
        description="how sure each triangulated keypoint is: 3D uncertainty from its views, and jitter",
    ),
    Stage(
        name="pointcloud",
        func=pointcloud_frame,
        inputs={"manifest": Input("context.manifest"), "frame": Input("context.frame")},
        outputs={
            "points": output(
                "frame point xyz",
                "float32",
                "voxel-downsampled cloud, metres, world frame, padded with NaN beyond count",
            ),
            "normals": output("frame point xyz", "float32", "unit normals of the points (NaN padding)"),
            "count": output("frame", "int32", "number of valid points; 0 = no usable cloud, ICP skipped"),
        },
        config_section="pointcloud",
        version="1",
        files=pointcloud_files,
        dim_sizes=_pointcloud_sizes,
        block=CHEAP_BLOCK,
        derived=("points", "normals"),
        derive=derive_cloud,
        description="multiview-stereo point clouds: units, voxel downsampling, normals",
    ),
    Stage(
        name="silhouettes",
        func=silhouettes_frame,
        inputs={"manifest": Input("context.manifest"), "frame": Input("context.frame")},
        outputs={
            "masks": output(
                "frame view mask_y mask_x",
                "uint8",
                "person masks of the fitting views, image size / silhouettes.reduction: 1 person, 0 background, "
                "255 no silhouette",
            ),
            "source": output(
                "frame view", "int8", "where each mask comes from: 0 none, 1 background subtraction, 2 segmentation"
            ),
        },
        config_section="silhouettes",
        version="1",
        files=silhouettes_files,
        active_for=silhouettes_active_for,
        dim_sizes=_silhouette_sizes,
        block=CHEAP_BLOCK,
        summarize=summarize_silhouettes,
        description="person silhouettes per fitting view (sequences without clouds): background subtraction or segmentation",
    ),
    fit_stage(
        "fit_torso",
        fit_torso_frame,
        {"keypoints3d": Input("triangulate.keypoints3d"), "detected": Input("detect.people_count", optional=True)},
        config_section="fit_torso",
        version="6",
        description="phase 1: torso keypoints, global rotation + translation",
    ),
    fit_stage(
        "fit_keypoints",
        fit_keypoints_frame,
        {
            "keypoints3d": Input("triangulate.keypoints3d"),
            "params": Input("fit_torso.params"),
            "face_views": Input("triangulate.face_views"),
            "cameras": Input("context.cameras"),
            "detected": Input("detect.people_count", optional=True),
        },
        config_section="fit_keypoints",
        version="8",
        description="phase 2: all keypoints, weak priors, from the limbs turned towards them",
    ),
    Stage(
        name="identity",
        func=identity_reduce,
        inputs={
            "params": Input("fit_keypoints.params"),
            "keypoints3d": Input("triangulate.keypoints3d"),
            "points": Input("pointcloud.points", lazy=True),
            "normals": Input("pointcloud.normals", lazy=True),
            "count": Input("pointcloud.count"),
            "track_id": Input("track.track_id"),
            "masks": Input("silhouettes.masks", lazy=True),
            "cameras": Input("context.cameras"),
            "detected": Input("detect.people_count", lazy=True),
        },
        outputs={
            "params": output(
                "person param",
                "float64",
                "the sequence identity (its identity columns; the rest is the first key frame's pose)",
            ),
            "key_frames": output(
                "person key_frame", "int32", "frame numbers of the key frames of the joint identity fit (-1 = unused)"
            ),
            "fixed": output(
                "person",
                "int8",
                "1 = later stages hold this identity fixed; 0 = they fit identity per frame (mode per_frame)",
            ),
            "cost": output(
                "person",
                "float32",
                "final cost of the joint fit (half the sum of squared residuals in sigmas); NaN in per_frame mode",
            ),
            "track_id": output(
                "person",
                "int32",
                "the track (several people) whose frames the identity is fitted from; later stages hold it only where the slot holds that track; -1 = single person",
            ),
        },
        config_section="identity",
        version="10",
        kind="reduction",
        key_extra=models_key,
        dim_sizes=_identity_sizes,
        summarize=summarize_identity,
        description="one identity per person and sequence, fitted jointly over key frames",
    ),
    fit_icp_stage("fit_icp_1", after="fit_keypoints", description="phase 3, pass 1: ICP to the point cloud"),
    fit_icp_stage("fit_icp_2", after="fit_icp_1", description="phase 3, pass 2: ICP to the point cloud"),
    flow_stage(
        "flow_1",
        after="fit_icp_2",
        description="optical-flow propagation, pass 1: neighbours' meshes moved by flow, re-fitted",
    ),
    flow_stage(
        "flow_2",
        after="flow_1",
        description="optical-flow propagation, pass 2: neighbours' meshes moved by flow, re-fitted",
    ),
    flow_stage(
        "flow_3",
        after="flow_2",
        description="optical-flow propagation, pass 3: neighbours' meshes moved by flow, re-fitted",
    ),
    Stage(
        name="joint_uncertainty",
        func=joint_uncertainty_frame,
        inputs={
            "params": Input("flow_3.params"),
            "keypoints3d": Input("triangulate.keypoints3d", optional=True),
            "sigma": Input("uncertainty.sigma", optional=True),
            "identity_fixed": Input("identity.fixed", optional=True),
            "identity_track": Input("identity.track_id", optional=True),
            "track_id": Input("track.track_id"),
            "track_frames": Input("track.frames"),
            "frame": Input("context.frame"),
            "detected": Input("detect.people_count", optional=True),
        },
        outputs={
            "std": output(
                "frame person keypoint xyz",
                "float32",
                "how sure each keypoint of the final fit (flow_3) is: per-axis standard deviation (world x, y, z) of "
                "its error, metres, from the fit's Gauss-Newton covariance with the targets' noise, calibrated on the "
                "simulator's dev seeds; NaN where there is no fit or no such model keypoint",
            ),
            "misfit": output(
                "frame person group",
                "float32",
                "per-axis RMS misfit of the fit to its targets per group (body, hands, face) beyond the "
                "triangulation's noise, metres; NaN for a group without targets",
            ),
        },
        config_section="flow",
        version="3",
        dim_sizes=_joint_uncertainty_sizes,
        block=CHEAP_BLOCK,
        summarize=summarize_joint_uncertainty,
        description="how sure each fitted joint of the final fit is: per-axis 3D std from the fit's covariance",
    ),
    Stage(
        name="adam_targets",
        func=targets_reduce,
        inputs={
            "vertices": Input("fit_icp_2.vertices"),
            "fit_keypoints": Input("fit_icp_2.keypoints"),
            "keypoints3d": Input("triangulate.keypoints3d"),
        },
        outputs={
            "vertex_index": output(
                "keypoint support",
                "int32",
                "learned detection regressor (paper 5.1), vertices of each keypoint's row (indices into fit_icp_2.vertices); -1 = unused",
            ),
            "weight": output(
                "keypoint support",
                "float64",
                "weights of those vertices (>= 0, each learned row sums to 1; 0 = unused); keypoint k = sum_j weight[k, j] * vertices[vertex_index[k, j]]",
            ),
            "learned": output(
                "keypoint",
                "int8",
                "1 = row learned; 0 = too few valid detections (min_samples) or none near the mesh, row empty",
            ),
            "samples": output(
                "keypoint", "int32", "frames with a valid detection of the keypoint among the frames used"
            ),
            "rms_learned": output(
                "keypoint",
                "float32",
                "RMS distance of the learned regressor's keypoint to the detections over the frames used, metres; NaN = not learned",
            ),
            "rms_model": output("keypoint", "float32", "the same for the fit's own (hand-made) keypoints, metres"),
            "cv_rms_learned": output(
                "keypoint",
                "float32",
                "RMS distance to held-out subjects' detections of the target learned without them (adam.targets.cv_folds), metres; NaN = not checked",
            ),
            "cv_rms_model": output(
                "keypoint",
                "float32",
                "the same for the fit's own (hand-made) keypoints on the same samples, metres; a target is learned only where cv_rms_learned is the lower",
            ),
            "sequence_used": output(
                "sequence", "int8", "per dataset sequence (dataset order) 1 = used; 0 = excluded (no usable fit)"
            ),
            "sequence_frames": output("sequence", "int32", "frames of each sequence used"),
            "sequence_failed": output(
                "sequence",
                "int32",
                "frames of each sequence not used because the fit failed (not finished, or off its detections by more than max_fit_error_m)",
            ),
        },
        config_section="adam",
        version="2",
        kind="reduction",
        over="dataset",
        dim_sizes=_targets_sizes,
        summarize=summarize_targets,
        active=adam_active,
        description="Adam (paper §5.1): learned detection targets, a sparse vertex regressor over the population",
    ),
    Stage(
        name="adam_delta",
        func=delta_frame,
        inputs={
            "vertices": Input("fit_icp_2.vertices"),
            "points": Input("pointcloud.points"),
            "normals": Input("pointcloud.normals"),
            "count": Input("pointcloud.count"),
        },
        outputs={
            "offsets": output(
                "frame person vertex",
                "float32",
                "clothes and hair (paper 5.2), displacement of each fit_icp_2 vertex along its normal onto the cloud, metres; NaN = empty slot",
            ),
            "matched": output(
                "frame person vertex",
                "int8",
                "1 = the vertex had a cloud correspondence within the distance and normal-angle gates",
            ),
            "vertices": output(
                "frame person vertex xyz",
                "float32",
                "the displaced surface (fit vertices + normals * offsets), metres, world frame",
            ),
        },
        config_section="adam",
        version="1",
        dim_sizes=_delta_sizes,
        summarize=summarize_delta,
        active=adam_active,
        description="Adam (paper §5.2): clothes and hair, per-vertex normal offsets onto the cloud (eq. 11)",
    ),
    Stage(
        name="adam_shape",
        func=shape_reduce,
        inputs={"vertices": Input("adam_delta.vertices"), "params": Input("fit_icp_2.params")},
        outputs={
            "mean": output(
                "vertex xyz", "float64", "mean unposed (rest-pose) Δ-fitted mesh of the population, metres (paper 5.3)"
            ),
            "components": output(
                "component vertex xyz",
                "float32",
                "orthonormal PCA directions of the unposed meshes, by variance (mesh = mean + sum_k c_k stddev_k components_k)",
                chunks=(1, -1, -1),
            ),
            "stddev": output(
                "component", "float64", "standard deviation of the unposed meshes along each component, metres"
            ),
            "explained_variance_ratio": output(
                "component", "float64", "share of the meshes' total variance each component explains"
            ),
            "sequence_meshes": output(
                "sequence",
                "int32",
                "unposed meshes each dataset sequence contributed (frames x persons with a fit and a Δ)",
            ),
            "reconstruction_rms": output(
                "sequence",
                "float32",
                "RMS vertex distance of each sequence's meshes to their K-component reconstruction, metres; NaN = none",
            ),
        },
        config_section="adam",
        version="1",
        kind="reduction",
        over="dataset",
        dim_sizes=_shape_sizes,
        summarize=summarize_shape,
        active=adam_active,
        description="Adam (paper §5.3): Δ-fitted surfaces unposed by inverse LBS, PCA shape space",
    ),
]

KEYPOINT_STAGES = {s.name: s.keypoints_artifact for s in STAGES if s.keypoints_artifact}
"""Stages whose output holds 3D keypoints in the TOTAL_137 layout (exportable as keypoints3d.npz), in table order."""

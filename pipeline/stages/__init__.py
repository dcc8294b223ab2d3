"""The stage table: every stage declared once (DESIGN.md §3), one module per stage family.

Adapters in the family modules only reshape; compute lives in `totalcapture.tasks`.
"""

from __future__ import annotations

from totalcapture.pipeline.engine.graph import Input, Stage
from totalcapture.pipeline.stages.adam import (
    TARGETS_OUTPUTS,
    _targets_sizes,
    adam_active,
    summarize_targets,
    targets_reduce,
)
from totalcapture.pipeline.stages.fit import (
    FIT_OUTPUTS,
    _fit_sizes,
    fit_icp_frame,
    fit_keypoints_frame,
    fit_torso_frame,
    models_key,
    summarize_fit,
)
from totalcapture.pipeline.stages.people import COUNTS, _track_sizes, summarize_track, track_active, track_reduce
from totalcapture.pipeline.stages.sources import (
    _ingest_sizes,
    _pointcloud_sizes,
    ingest_files,
    ingest_frame,
    pointcloud_files,
    pointcloud_frame,
)
from totalcapture.pipeline.stages.temporal import (
    _flow_sizes,
    _identity_sizes,
    flow_frame,
    identity_reduce,
    summarize_flow,
    summarize_identity,
)
from totalcapture.pipeline.stages.triangulate import _triangulate_sizes, summarize_triangulation, triangulate_frame

FLOW_PASSES = 3
"""Optical-flow propagation passes (paper §5.4: three)."""

STAGES: list[Stage] = [
    Stage(
        name="ingest",
        func=ingest_frame,
        inputs={"manifest": Input("context.manifest"), "frame": Input("context.frame")},
        outputs=("detections2d", "people_count", "body3d", "person_views", *COUNTS),
        config_section="ingest",
        version="1",
        files=ingest_files,
        dim_sizes=_ingest_sizes,
        description="OpenPose detections of the fitting cameras (several people: associated across views)",
    ),
    Stage(
        name="track",
        func=track_reduce,
        inputs={
            "body3d": Input("ingest.body3d"),
            "person_views": Input("ingest.person_views"),
            "manifest": Input("context.manifest"),
        },
        outputs=("frames", "source", "track_id", "new_ids", "ended_early"),
        config_section="track",
        version="1",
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
        },
        outputs=("keypoints3d", "inlier_views", "reprojection_error"),
        config_section="triangulate",
        version="2",
        keypoints_artifact="keypoints3d",
        dim_sizes=_triangulate_sizes,
        summarize=summarize_triangulation,
        description="RANSAC + weighted DLT + Gauss-Newton triangulation",
    ),
    Stage(
        name="pointcloud",
        func=pointcloud_frame,
        inputs={"manifest": Input("context.manifest"), "frame": Input("context.frame")},
        outputs=("points", "normals", "count"),
        config_section="pointcloud",
        version="1",
        files=pointcloud_files,
        dim_sizes=_pointcloud_sizes,
        description="multiview-stereo point clouds: units, voxel downsampling, normals",
    ),
    Stage(
        name="fit_torso",
        func=fit_torso_frame,
        inputs={"keypoints3d": Input("triangulate.keypoints3d")},
        outputs=FIT_OUTPUTS,
        config_section="fit_torso",
        version="2",
        key_extra=models_key,
        keypoints_artifact="keypoints",
        dim_sizes=_fit_sizes,
        summarize=summarize_fit,
        description="phase 1: torso keypoints, global rotation + translation",
    ),
    Stage(
        name="fit_keypoints",
        func=fit_keypoints_frame,
        inputs={"keypoints3d": Input("triangulate.keypoints3d"), "params": Input("fit_torso.params")},
        outputs=FIT_OUTPUTS,
        config_section="fit_keypoints",
        version="2",
        key_extra=models_key,
        keypoints_artifact="keypoints",
        dim_sizes=_fit_sizes,
        summarize=summarize_fit,
        description="phase 2: all keypoints, weak priors",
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
        },
        outputs=("params", "key_frames", "fixed", "cost", "track_id"),
        config_section="identity",
        version="2",
        kind="reduction",
        key_extra=models_key,
        dim_sizes=_identity_sizes,
        summarize=summarize_identity,
        description="one identity per person and sequence, fitted jointly over key frames",
    ),
    *[
        Stage(
            name=f"fit_icp_{i}",
            func=fit_icp_frame,
            inputs={
                "keypoints3d": Input("triangulate.keypoints3d"),
                "params": Input(f"{'fit_keypoints' if i == 1 else f'fit_icp_{i - 1}'}.params"),
                "points": Input("pointcloud.points"),
                "normals": Input("pointcloud.normals"),
                "count": Input("pointcloud.count"),
                "identity": Input("identity.params"),
                "identity_fixed": Input("identity.fixed"),
                "identity_track": Input("identity.track_id"),
                "track_id": Input("track.track_id"),
                "track_frames": Input("track.frames"),
                "frame": Input("context.frame"),
            },
            outputs=FIT_OUTPUTS,
            config_section="fit_icp",
            version="4",
            key_extra=models_key,
            keypoints_artifact="keypoints",
            dim_sizes=_fit_sizes,
            summarize=summarize_fit,
            description=f"phase 3, pass {i}: ICP to the point cloud",
        )
        for i in (1, 2)
    ],
    *[
        Stage(
            name=f"flow_{i}",
            func=flow_frame,
            inputs={
                "params": Input(f"{'fit_icp_2' if i == 1 else f'flow_{i - 1}'}.params", (-1, 0, 1), optional=True),
                "vertices": Input(f"{'fit_icp_2' if i == 1 else f'flow_{i - 1}'}.vertices", (-1, 0, 1), optional=True),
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
                **({"filled_before": Input(f"flow_{i - 1}.filled", optional=True)} if i > 1 else {}),
            },
            outputs=(*FIT_OUTPUTS, "propagated", "support", "filled"),
            config_section="flow",
            version="2",
            key_extra=models_key,
            keypoints_artifact="keypoints",
            dim_sizes=_flow_sizes,
            summarize=summarize_flow,
            description=f"optical-flow propagation, pass {i}: neighbours' meshes moved by flow, re-fitted",
        )
        for i in range(1, FLOW_PASSES + 1)
    ],
    Stage(
        name="adam_targets",
        func=targets_reduce,
        inputs={
            "vertices": Input("fit_icp_2.vertices"),
            "fit_keypoints": Input("fit_icp_2.keypoints"),
            "keypoints3d": Input("triangulate.keypoints3d"),
        },
        outputs=TARGETS_OUTPUTS,
        config_section="adam",
        version="1",
        kind="reduction",
        over="dataset",
        dim_sizes=_targets_sizes,
        summarize=summarize_targets,
        active=adam_active,
        description="Adam (paper §5.1): learned detection targets, a sparse vertex regressor over the population",
    ),
]

KEYPOINT_STAGES = {s.name: s.keypoints_artifact for s in STAGES if s.keypoints_artifact}
"""Stages whose output holds 3D keypoints in the TOTAL_137 layout (exportable as keypoints3d.npz), in table order."""

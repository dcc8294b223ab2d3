"""A crowd with bodies (issue 15): every person a clothed, posed ground-truth model mesh walking along the crowd
paths, and the MVS-like point cloud of the whole scene.

World frame as in `tasks.sim.crowd` and the studio simulator (`tasks.sim.subject`): metres, y pointing down,
floor at y = 0.

- **People** (`crowd_bodies`): person p is the studio simulator's subject (`build_subject`) of its own
  `SimulationConfig` (own seed: identity, clothing, gestures, keypoint definition), moved rigidly per frame so that
  its pelvis (MidHip, x and z) follows the crowd path (`tasks.sim.crowd.crowd_paths`) and it faces along it.
  Its keypoints (the subject's own, e.g. the simulator's keypoint definition) are moved with it: they are the
  ground truth that `simulate_crowd(..., keypoints_world=...)` detects.
- **Cloud** (`crowd_cloud`): the people's meshes in one `open3d` ray-casting scene, every fitting view cast
  (each view's ray sees the nearest person: people occlude each other) and fused by
  `tasks.sim.clouds.fuse_point_cloud` exactly as the single-person simulator does, with its floor and clutter
  points when the config asks for them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from totalcapture.schemas.camera import CameraArrays
from totalcapture.schemas.keypoints import BODY_25, TOTAL_137
from totalcapture.schemas.multiperson import CrowdConfig
from totalcapture.schemas.simulation import SimulationConfig
from totalcapture.tasks.geometry.camera import scaled_cameras
from totalcapture.tasks.geometry.mesh import raycasting_scene, stack_meshes, vertex_normals
from totalcapture.tasks.models.body_model import BodyModel
from totalcapture.tasks.sim.clouds import PointCloud, fuse_point_cloud
from totalcapture.tasks.sim.crowd import crowd_paths
from totalcapture.tasks.sim.render import cast_view, mesh_roi, pixel_directions
from totalcapture.tasks.sim.subject import build_subject

_MID_HIP = TOTAL_137.slices["body25"].start + BODY_25.index("MidHip")


@dataclasses.dataclass(frozen=True, eq=False)
class CrowdBodies:
    """The people of a crowd as meshes (F frames, P people, V vertices of the ground-truth model)."""

    verts_world: np.ndarray
    """(frame, person, vertex, 3) float64 clothed posed vertices, metres, world; NaN where the person is absent."""
    keypoints_world: np.ndarray
    """(frame, person, 137, 3) float64 keypoints (under the clothing), metres, world; NaN where absent."""
    present: np.ndarray
    """(frame, person) bool."""
    faces: np.ndarray
    """(triangle, 3) int64, the model's (the same for every person)."""
    sparse_region: np.ndarray
    """(person, vertex) int8: 0 body, 1 hand, 2 face (point-cloud thinning, surface regions)."""
    height_m: np.ndarray
    """(person,) statures of the unclothed rest bodies, metres."""
    seeds: np.ndarray
    """(person,) int64 the seed of each person's `SimulationConfig`."""


def place_on_path(
    points: np.ndarray, pelvis: np.ndarray, facing: float, centre_xz: np.ndarray, heading: np.ndarray
) -> np.ndarray:
    """Move a subject rigidly per frame onto a path: pelvis (x, z) to `centre_xz`, facing `facing` to `heading`.

    Args:
        points: (frame, N, 3) metres, world (y down), the subject as built (facing `facing`).
        pelvis: (frame, 3) the subject's pelvis, metres.
        facing: the subject's facing, radians (it faces R_y(facing) (0, 0, -1), as `tasks.sim.subject`).
        centre_xz: (frame, 2) path positions (world x, z), metres. heading: (frame,) path headings, radians
            (the `tasks.sim.crowd` convention: R_y(a) (0, 0, -1) is the direction of travel).
    Returns:
        (frame, N, 3) float64 metres: R_y(heading - facing) (p - pelvis_xz) + centre_xz per frame (y unchanged).
    """
    points = np.asarray(points, dtype=np.float64)
    n_f = points.shape[0]
    if points.ndim != 3 or points.shape[2] != 3 or pelvis.shape != (n_f, 3):
        raise ValueError(f"points, pelvis: expected (frame, N, 3) and (frame, 3), got {points.shape}, {pelvis.shape}")
    if centre_xz.shape != (n_f, 2) or heading.shape != (n_f,):
        raise ValueError(f"centre_xz, heading: expected ({n_f}, 2), ({n_f},), got {centre_xz.shape}, {heading.shape}")
    a = np.asarray(heading, np.float64) - facing
    c, s = np.cos(a), np.sin(a)
    rot = np.zeros((n_f, 3, 3))  # R_y(a): x' = c x + s z, z' = -s x + c z
    rot[:, 0, 0], rot[:, 0, 2], rot[:, 1, 1], rot[:, 2, 0], rot[:, 2, 2] = c, s, 1.0, -s, c
    origin = np.stack([pelvis[:, 0], np.zeros(n_f), pelvis[:, 2]], axis=1)  # (frame, 3)
    target = np.stack([centre_xz[:, 0], np.zeros(n_f), centre_xz[:, 1]], axis=1)
    return np.einsum("fab,fnb->fna", rot, points - origin[:, None]) + target[:, None]  # (frame, N, 3)


def crowd_bodies(
    model: BodyModel,
    config: CrowdConfig,
    subject_configs: Sequence[SimulationConfig],
    rng: np.random.Generator,
    enter_frame: np.ndarray | None = None,
    leave_frame: np.ndarray | None = None,
) -> CrowdBodies:
    """Posed clothed meshes and keypoints of `config.people` people on the crowd paths (module docstring).

    Args:
        model: the ground-truth model (TOTAL_137 keypoints).
        config: people, frames, fps, arena and path parameters (its statures are not used: each person has the
            stature of their own identity).
        subject_configs: one `SimulationConfig` per person (seed, motion, clothing, keypoint definition,
            population); its frames and fps must be the crowd's.
        rng: random generator of the paths.
        enter_frame, leave_frame: (person,) the person is present in frames [enter, leave); None = always.
    """
    n_p, n_f = config.people, config.frames
    if len(subject_configs) != n_p:
        raise ValueError(f"subject_configs: expected one per person ({n_p}), got {len(subject_configs)}")
    for p, sc in enumerate(subject_configs):
        if sc.frames != n_f or sc.fps != config.fps:
            raise ValueError(
                f"subject_configs[{p}]: frames {sc.frames}, fps {sc.fps}; expected the crowd's {n_f}, {config.fps}"
            )
    enter = np.zeros(n_p, np.int64) if enter_frame is None else np.asarray(enter_frame, np.int64)
    leave = np.full(n_p, n_f, np.int64) if leave_frame is None else np.asarray(leave_frame, np.int64)
    if enter.shape != (n_p,) or leave.shape != (n_p,):
        raise ValueError(f"enter_frame, leave_frame: expected shape ({n_p},), got {enter.shape}, {leave.shape}")
    present = (np.arange(n_f)[:, None] >= enter[None]) & (np.arange(n_f)[:, None] < leave[None])  # (frame, person)
    centre_xz, heading = crowd_paths(config, rng, present)  # (frame, person, 2), (frame, person)
    n_v = model.num_verts_out
    verts = np.full((n_f, n_p, n_v, 3), np.nan)
    kp = np.full((n_f, n_p, len(TOTAL_137), 3), np.nan)
    sparse = np.zeros((n_p, n_v), np.int8)
    heights = np.zeros(n_p)
    for p, sc in enumerate(subject_configs):
        sub = build_subject(model, sc)
        pelvis = sub.keypoints_world[:, _MID_HIP]
        both = np.concatenate([sub.verts_world, sub.keypoints_world], axis=1)  # (frame, V + 137, 3)
        moved = place_on_path(both, pelvis, sub.facing, centre_xz[:, p], heading[:, p])
        here = present[:, p, None, None]
        verts[:, p] = np.where(here, moved[:, :n_v], np.nan)
        kp[:, p] = np.where(here, moved[:, n_v:], np.nan)
        sparse[p] = sub.sparse_region
        heights[p] = sub.height_m
    return CrowdBodies(
        verts_world=verts,
        keypoints_world=kp,
        present=present,
        faces=np.asarray(model.faces, np.int64),
        sparse_region=sparse,
        height_m=heights,
        seeds=np.array([sc.seed for sc in subject_configs], np.int64),
    )


def scene_mesh(verts: np.ndarray, faces: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The present people of one frame as one mesh (`tasks.geometry.mesh.stack_meshes`): verts (n * vertex, 3),
    faces (n * triangle, 3) int64 and person (n * vertex,) int64 the person of each vertex."""
    return stack_meshes(verts, faces, present)


def scale_cameras(cameras: CameraArrays, width: int) -> CameraArrays:
    """The same cameras with images `width` pixels wide (`tasks.geometry.camera.scaled_cameras`), to render the
    cloud at a lower resolution."""
    return scaled_cameras(cameras, width / cameras.image_sizes()[:, 0].astype(np.float64))


def crowd_cloud(
    verts: np.ndarray,
    faces: np.ndarray,
    sparse_region: np.ndarray,
    present: np.ndarray,
    cameras: CameraArrays,
    config: SimulationConfig,
    rng: np.random.Generator,
    static_points: tuple[np.ndarray, np.ndarray] | None = None,
    nthreads: int = 0,
    directions: Sequence[np.ndarray] | None = None,
) -> PointCloud:
    """The point cloud of one frame of the crowd (module docstring).

    Args:
        verts: (person, vertex, 3) metres, world; faces: (triangle, 3); sparse_region: (person, vertex) int8;
        present: (person,) bool, the people in the scene this frame.
        cameras: the fitting views, at the resolution to cast (see `scale_cameras`).
        config: the cloud settings (`point_*`, `voxel_size_m`, `normal_noise_rad`, `cloud_normals`).
        rng: random generator (thinning, noise, outliers). static_points: floor and clutter, or None.
        nthreads: open3d threads (0 = all cores).
        directions: per view the (height, width, 2) `pixel_directions` of `cameras`, to reuse across frames.
    """
    if sparse_region.shape != verts.shape[:2]:
        raise ValueError(f"sparse_region: expected shape {verts.shape[:2]} (person, vertex), got {sparse_region.shape}")
    all_v, all_f, _ = scene_mesh(verts, faces, present)
    if all_v.shape[0] == 0:
        empty = np.zeros((0, 3), np.float32)
        return PointCloud(empty, empty.copy(), np.zeros(0, np.int16))
    scene = raycasting_scene(all_v, all_f)
    normals = vertex_normals(all_v, all_f)
    rois = mesh_roi(all_v, cameras)
    hits = []
    for v in range(cameras.n_views):
        if directions is None:
            w, h = (int(x) for x in cameras.image_sizes()[v])
            xy = pixel_directions(cameras.K[v], cameras.dist[v], w, h)
        else:
            xy = directions[v]
        hits.append(cast_view(scene, cameras.select(v), rois[v], nthreads, xy))
    return fuse_point_cloud(
        hits,
        cameras,
        all_f,
        normals,
        sparse_region[present].reshape(-1),
        rng,
        stride=config.point_stride_px,
        voxel_size=config.voxel_size_m,
        min_views=config.point_min_views,
        sigma=config.point_sigma_m,
        outlier_rate=config.point_outlier_rate,
        keep_hands=config.point_keep_hands,
        keep_face=config.point_keep_face,
        normal_noise=config.normal_noise_rad,
        normals=config.cloud_normals,
        static_points=static_points,
    )


__all__ = ["CrowdBodies", "crowd_bodies", "crowd_cloud", "place_on_path", "scale_cameras", "scene_mesh"]

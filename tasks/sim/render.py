"""A camera dome and CPU ray-cast rendering (open3d `RaycastingScene`) of a textured mesh: colour, mask, depth.

Conventions (shared with `tasks.geometry.camera`): `x_cam = R X + t`, metres; pixel `(u, v)` = `K distort(x_cam / z)`;
the centre of pixel (row i, column j) is at `(u, v) = (j, i)`. The world frame of the simulator is the Panoptic
one: y points down, the floor is the plane y = 0, the subject stands around the origin.

Lens distortion is handled exactly: each pixel's ray goes through its *undistorted* normalized coordinates
(`undistort_pixels`), so a rendered pixel and `project_points` of the surface point it shows agree to the
undistortion's precision (well under 0.01 px for the small distortions used here).

Images are shaded procedurally: albedo from a 3D value-noise texture evaluated at the *rest-pose* position of the
surface point (so the texture moves with the body, as optical flow needs), Lambert shading with a key and a fill
light, a static textured background per camera, and Gaussian sensor noise.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
from totalcapture.tasks.geometry.camera import CameraArrays, project_points, undistort_pixels
from totalcapture.tasks.geometry.mesh import cast_rays

REGION_SKIN, REGION_SHIRT, REGION_LOWER, REGION_HAIR = 0, 1, 2, 3
"""Surface regions of a (clothed) subject, used for texturing: skin, shirt, trousers/skirt, hair."""


# ------------------------------------------------------------------------------------------------ cameras
def look_at(centres: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera rotations and translations of cameras at `centres` looking at `targets` (y-down world).

    Args:
        centres: (view, 3) camera centres, metres.
        targets: (view, 3) points the optical axes go through, metres.

    Returns:
        R (view, 3, 3), t (view, 3): image x to the right, image y down (towards +y world).
    """
    z = targets - centres
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    down = np.array([0.0, 1.0, 0.0])
    y = down - (z @ down)[:, None] * z
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)  # rows are the camera axes in world coordinates
    t = -np.einsum("vab,vb->va", R, centres)
    return R, t


def _van_der_corput(k: int, base: int = 2) -> float:
    out, denom = 0.0, 1.0
    while k:
        k, rem = divmod(k, base)
        denom *= base
        out += rem / denom
    return out


def dome_cameras(
    n_fit: int,
    n_eval: int,
    width: int,
    height: int,
    rng: np.random.Generator,
    radius_m: tuple[float, float] = (2.5, 3.0),
    focal_px: tuple[float, float] = (1100.0, 1250.0),
    reference_width_px: float = 1920.0,
    max_k1: float = 0.05,
    centre: tuple[float, float, float] = (0.0, -0.95, 0.0),
) -> tuple[CameraArrays, np.ndarray]:
    """A Panoptic-like dome: cameras over a sphere around the subject at varied heights, all looking at it.

    Fitting and evaluation cameras are interleaved along one golden-angle spiral over elevations -12..50 degrees
    (camera heights about 0.4-3.2 m above the floor), so the held-out views are spread over the dome too.

    Args:
        n_fit, n_eval: numbers of fitting and evaluation cameras.
        width, height: image size, pixels; HD-like intrinsics are scaled by width / reference_width_px.
        rng: random generator (positions, aim points, focal lengths, principal points, distortion are jittered).
        radius_m: range of camera distances from `centre`, metres.
        focal_px: range of focal lengths at `reference_width_px`, pixels.
        max_k1: radial k1 drawn in [-max_k1, max_k1 / 2]; k2 in +-max_k1 / 3; p1, p2 in +-max_k1 / 100; k3 = 0.
        centre: dome centre (world, y down), metres.

    Returns:
        the cameras (image size width x height) and is_eval (view,) bool.
    """
    n = n_fit + n_eval
    if n_fit < 2 or n_eval < 0:
        raise ValueError(f"n_fit, n_eval: expected n_fit >= 2 and n_eval >= 0, got {n_fit}, {n_eval}")
    golden = np.pi * (3.0 - np.sqrt(5.0))
    i = np.arange(n)
    azimuth = i * golden + rng.uniform(0, 2 * np.pi) + rng.uniform(-0.08, 0.08, n)
    frac = np.array([_van_der_corput(k + 1) for k in range(n)])  # well-spread heights, decoupled from azimuth
    elevation = np.deg2rad(-12.0 + 62.0 * frac) + rng.uniform(-0.04, 0.04, n)
    radius = rng.uniform(radius_m[0], radius_m[1], n)
    c = np.asarray(centre, dtype=np.float64)
    centres = c + radius[:, None] * np.stack(
        [np.cos(elevation) * np.cos(azimuth), -np.sin(elevation), np.cos(elevation) * np.sin(azimuth)], axis=1
    )
    targets = c + rng.normal(scale=[0.05, 0.08, 0.05], size=(n, 3))
    R, t = look_at(centres, targets)
    scale = width / reference_width_px
    f = rng.uniform(focal_px[0], focal_px[1], n) * scale
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = f * rng.uniform(0.998, 1.002, n)
    K[:, 1, 1] = f * rng.uniform(0.998, 1.002, n)
    K[:, 0, 2] = (width - 1) / 2.0 + rng.uniform(-0.01, 0.01, n) * width
    K[:, 1, 2] = (height - 1) / 2.0 + rng.uniform(-0.01, 0.01, n) * height
    K[:, 2, 2] = 1.0
    dist = np.zeros((n, 5))
    dist[:, 0] = rng.uniform(-max_k1, max_k1 / 2.0, n)
    dist[:, 1] = rng.uniform(-max_k1 / 3.0, max_k1 / 3.0, n)
    dist[:, 2:4] = rng.uniform(-max_k1 / 100.0, max_k1 / 100.0, (n, 2))
    is_eval = np.zeros(n, dtype=bool)
    if n_eval:
        is_eval[np.floor((np.arange(n_eval) + 0.5) * n / n_eval).astype(np.int64)] = True  # spacing >= 1: distinct
    size = np.tile([width, height], (n, 1))
    return CameraArrays(K, dist, R, t, size), is_eval


# ------------------------------------------------------------------------------------------------ scene
@dataclasses.dataclass(frozen=True)
class ViewHits:
    """What each pixel of one view sees (row-major over the full image)."""

    depth: np.ndarray
    """(height, width) float32, metres: z of the hit in the camera frame; 0 where the ray misses."""
    triangle: np.ndarray
    """(height, width) int64: index of the hit triangle, -1 = background."""
    bary: np.ndarray
    """(height, width, 2) float32: barycentric (u, v) of the hit in its triangle."""

    @property
    def mask(self) -> np.ndarray:
        """(height, width) bool: the pixel shows the mesh."""
        return self.triangle >= 0


def mesh_roi(verts: np.ndarray, cameras: CameraArrays, margin: int = 3) -> np.ndarray:
    """Pixel box of the mesh in each view: (view, 4) int64 rows `u0, v0, u1, v1` (inclusive-exclusive), clipped to
    each camera's image size."""
    uv = project_points(verts, cameras.K, cameras.dist, cameras.R, cameras.t).uv  # (view, vertex, 2)
    with np.errstate(invalid="ignore"):
        lo = np.floor(np.nanmin(uv, axis=1)).astype(np.int64) - margin
        hi = np.ceil(np.nanmax(uv, axis=1)).astype(np.int64) + margin + 1
    size = cameras.image_sizes()  # (view, 2) width, height
    lo = np.clip(lo, 0, size)
    hi = np.clip(hi, 0, size)
    return np.concatenate([lo, np.maximum(hi, lo)], axis=1)


def cast_view(
    scene: o3d.t.geometry.RaycastingScene,
    camera: CameraArrays,
    roi: np.ndarray | None = None,
    nthreads: int = 0,
    xy_normalized: np.ndarray | None = None,
) -> ViewHits:
    """Ray-cast one camera: a ray per pixel through its undistorted direction.

    Args:
        scene: the mesh, world frame.
        camera: one camera (view = 1), with its image size.
        roi: optional (4,) pixel box `u0, v0, u1, v1` outside which nothing is hit (from `mesh_roi`).
        nthreads: open3d threads (0 = all cores).
        xy_normalized: optional (height, width, 2) undistorted normalized coordinates of every pixel of this camera
            (`pixel_directions`), to reuse across frames.
    """
    if camera.n_views != 1:
        raise ValueError(f"camera: expected one view, got {camera.n_views} (use cameras.select(v))")
    K, dist, R, t = camera.K, camera.dist, camera.R, camera.t
    width, height = camera.image_size()
    u0, v0, u1, v1 = (0, 0, width, height) if roi is None else (int(x) for x in roi)
    depth = np.zeros((height, width), dtype=np.float32)
    triangle = np.full((height, width), -1, dtype=np.int64)
    bary = np.zeros((height, width, 2), dtype=np.float32)
    if u1 <= u0 or v1 <= v0:
        return ViewHits(depth, triangle, bary)
    if xy_normalized is not None:
        xy = np.asarray(xy_normalized[v0:v1, u0:u1], dtype=np.float64).reshape(-1, 2)
    else:
        vv, uu = np.mgrid[v0:v1, u0:u1]
        uv = np.stack([uu, vv], axis=-1).reshape(1, -1, 2).astype(np.float64)
        xy = undistort_pixels(uv, K, dist)[0]  # (ray, 2) normalized, z = 1
    dirs_cam = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    dirs_world = dirs_cam @ R[0]  # R^T d for row vectors; |d_z| = 1 so s = z-depth
    centre = -R[0].T @ t[0]
    t_hit, tri, uvb, _ = cast_rays(scene, centre[None], dirs_world, nthreads)
    hit = tri >= 0
    shape = (v1 - v0, u1 - u0)
    depth[v0:v1, u0:u1] = np.where(hit, t_hit, 0.0).reshape(shape)
    triangle[v0:v1, u0:u1] = tri.reshape(shape)
    bary[v0:v1, u0:u1] = np.where(hit[:, None], uvb, 0.0).reshape(*shape, 2)
    return ViewHits(depth, triangle, bary)


def pixel_directions(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> np.ndarray:
    """(height, width, 2) float64 undistorted normalized coordinates of every pixel centre of one camera."""
    vv, uu = np.mgrid[0:height, 0:width]
    uv = np.stack([uu, vv], axis=-1).reshape(1, -1, 2).astype(np.float64)
    return undistort_pixels(uv, np.asarray(K)[None], np.asarray(dist)[None])[0].reshape(height, width, 2)


def interpolate(values: np.ndarray, faces: np.ndarray, triangle: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex `values` (vertex, C) at hits (N,) triangle, (N, 2) bary -> (N, C)."""
    tri = faces[triangle]  # (N, 3)
    u, v = bary[:, 0:1].astype(np.float64), bary[:, 1:2].astype(np.float64)
    return (1.0 - u - v) * values[tri[:, 0]] + u * values[tri[:, 1]] + v * values[tri[:, 2]]


def value_noise(p: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth lattice value noise in [0, 1] at points p (N, D) with lattice spacing `scale` (same units)."""
    q = np.asarray(p, dtype=np.float64) / scale
    i0 = np.floor(q)
    f = q - i0
    i0 = i0.astype(np.int64)
    w1 = f * f * (3.0 - 2.0 * f)  # smoothstep weights (N, D)
    w0 = 1.0 - w1
    d = q.shape[1]
    primes = (73856093, 19349663, 83492791)
    base = [i0[:, k] * primes[k] for k in range(d)]
    out = np.zeros(q.shape[0])
    for corner in range(1 << d):
        h = np.full(q.shape[0], (seed * 2654435761) & 0x7FFFFFFF, dtype=np.int64)
        weight = None
        for k in range(d):
            bit = (corner >> k) & 1
            h = h ^ (base[k] + bit * primes[k])
            wk = w1[:, k] if bit else w0[:, k]
            weight = wk if weight is None else weight * wk
        h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
        h = (h ^ (h >> 16)) & 0xFFFFFF
        out += weight * (h * (1.0 / 0xFFFFFF))
    return out


def fractal_noise(p: np.ndarray, scales: tuple[float, ...], seed: int) -> np.ndarray:
    """Sum of value-noise octaves (equal weights), centred: values roughly in [-0.5, 0.5]."""
    return sum(value_noise(p, s, seed + 17 * k) for k, s in enumerate(scales)) / len(scales) - 0.5


@dataclasses.dataclass(frozen=True)
class Appearance:
    """Colours of a subject: one base RGB (0..1) per region plus a texture seed."""

    colours: np.ndarray
    """(4, 3) float64 base albedo of REGION_SKIN, REGION_SHIRT, REGION_LOWER, REGION_HAIR."""
    shirt_period_m: float
    """Stripe period of the shirt, metres."""
    seed: int


def random_appearance(rng: np.random.Generator) -> Appearance:
    """Skin tone, cloth and hair colours and a stripe period, all drawn from `rng`."""
    skin = np.array([0.85, 0.64, 0.52]) * rng.uniform(0.45, 1.05) + rng.uniform(-0.03, 0.03, 3)
    shirt = rng.uniform(0.15, 0.85, 3)
    lower = np.array([0.15, 0.2, 0.4]) if rng.random() < 0.5 else rng.uniform(0.1, 0.6, 3)
    hair = np.array([0.12, 0.08, 0.05]) * rng.uniform(0.6, 3.0)
    return Appearance(
        colours=np.clip(np.stack([skin, shirt, lower, hair]), 0.02, 0.98),
        shirt_period_m=float(rng.uniform(0.015, 0.04)),
        seed=int(rng.integers(0, 2**31 - 1)),
    )


def albedo(points_rest: np.ndarray, region: np.ndarray, appearance: Appearance) -> np.ndarray:
    """Procedural albedo (N, 3) in [0, 1] at rest-pose surface points (N, 3) metres with region labels (N,).

    Fine detail at 3-30 mm everywhere (pores/freckles on skin, weave on cloth, strands in hair) so that optical
    flow and photometric terms have texture to lock on to.
    """
    s = appearance.seed
    base = appearance.colours[region]  # (N, 3)
    fine = fractal_noise(points_rest, (0.003, 0.006, 0.012), s)
    coarse = fractal_noise(points_rest, (0.03, 0.08), s + 1)
    out = base * (1.0 + 0.5 * fine[:, None] + 0.35 * coarse[:, None])
    skin = region == REGION_SKIN
    if np.any(skin):  # freckles / pores: sparse dark spots
        spots = value_noise(points_rest[skin], 0.004, s + 2) > 0.8
        out[skin] *= np.where(spots, 0.8, 1.0)[:, None]
    shirt = region == REGION_SHIRT
    if np.any(shirt):
        ps = points_rest[shirt]
        stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (ps[:, 1] + 0.3 * ps[:, 0]) / appearance.shirt_period_m)
        out[shirt] *= (0.7 + 0.45 * stripes)[:, None]
    lower = region == REGION_LOWER
    if np.any(lower):  # twill: fine diagonal lines
        pl = points_rest[lower]
        twill = np.sin(2 * np.pi * (pl[:, 1] + pl[:, 0] + pl[:, 2]) / 0.006)
        out[lower] *= (1.0 + 0.12 * twill)[:, None]
    hair = region == REGION_HAIR
    if np.any(hair):  # strands: noise stretched along the vertical
        ph = points_rest[hair] * np.array([1.0, 0.15, 1.0])
        out[hair] *= (1.0 + 0.8 * fractal_noise(ph, (0.002, 0.004), s + 3))[:, None]
    return np.clip(out, 0.0, 1.0)


def background_image(width: int, height: int, seed: int) -> np.ndarray:
    """A static, textured studio background (height, width, 3) float32 in [0, 1] for one camera."""
    import cv2

    rng = np.random.default_rng(seed)
    tint = rng.uniform(0.35, 0.65, 3).astype(np.float32)
    grad = np.linspace(1.0, 0.75, height, dtype=np.float32)[:, None]
    px = width / 960.0  # texture scale follows the image
    tex = np.zeros((height, width), dtype=np.float32)
    for cell, amp in ((180.0, 0.45), (60.0, 0.3), (14.0, 0.2), (5.0, 0.15)):
        c = max(cell * px, 1.0)
        grid = rng.random((int(height / c) + 3, int(width / c) + 3)).astype(np.float32) - 0.5
        up = cv2.resize(grid, (int(grid.shape[1] * c), int(grid.shape[0] * c)), interpolation=cv2.INTER_CUBIC)
        tex += amp * up[:height, :width]
    grain = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32), (0, 0), 0.8 * px)
    tex += 0.25 * grain
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float32) / np.float32(px)
    panel = rng.uniform(70, 140)
    lines = (np.abs(((uu + 0.3 * vv) % panel) - panel / 2) < 1.2) | (np.abs((vv % panel) - 1) < 1.0)
    img = tint[None, None, :] * (grad * (1.0 + tex))[:, :, None]
    img[lines] *= 0.6
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def shade_view(
    hits: ViewHits,
    faces: np.ndarray,
    normals_world: np.ndarray,
    verts_rest: np.ndarray,
    vertex_region: np.ndarray,
    appearance: Appearance,
    background: np.ndarray,
    rng: np.random.Generator,
    sensor_noise: float = 2.0,
    gain: float = 1.0,
) -> np.ndarray:
    """Colour image (height, width, 3) uint8 RGB of one view from its `ViewHits`.

    Args:
        faces: (triangle, 3) mesh triangles.
        normals_world: (vertex, 3) unit vertex normals of the posed mesh, world frame.
        verts_rest: (vertex, 3) rest-pose vertices (texture coordinates), metres.
        vertex_region: (vertex,) int region labels (REGION_*).
        background: (height, width, 3) float in [0, 1], this camera's static background.
        rng: generator of the sensor noise.
        sensor_noise: standard deviation of the additive noise, 8-bit grey levels.
        gain: exposure of this camera (multiplies the person's radiance).
    """
    img = np.array(background, dtype=np.float32, copy=True)
    img *= np.float32(255.0)
    mask = hits.mask
    if np.any(mask):
        tri = hits.triangle[mask]
        bary = hits.bary[mask]
        p_rest = interpolate(verts_rest, faces, tri, bary)
        n = interpolate(normals_world, faces, tri, bary)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        # lights in the y-down world: key from above-front-left, fill from the other side
        key = np.array([0.3, -0.8, 0.5])
        fill = np.array([-0.5, -0.2, -0.6])
        key, fill = key / np.linalg.norm(key), fill / np.linalg.norm(fill)
        shade = 0.3 + 0.6 * np.clip(n @ key, 0.0, None) + 0.25 * np.clip(n @ fill, 0.0, None)
        region = vertex_region[hits_majority_vertex(faces, tri, bary)]
        img[mask] = (albedo(p_rest, region, appearance) * (255.0 * gain * shade)[:, None]).astype(np.float32)
    noise = rng.standard_normal(img.shape, dtype=np.float32)
    noise *= np.float32(sensor_noise)
    img += noise
    img += np.float32(0.5)
    np.clip(img, 0.0, 255.0, out=img)
    return img.astype(np.uint8)


def hits_majority_vertex(faces: np.ndarray, triangle: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(N,) the vertex of each hit triangle with the largest barycentric weight."""
    w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
    return faces[triangle, np.argmax(w, axis=1)]


def rasterize_triangles(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixels whose centres lie inside any of the projected triangles (either winding).

    Args:
        uv: (triangle, 3, 2) pixel coordinates of the triangle corners (e.g. `project_points` of a mesh).
        width, height: image size, pixels.

    Returns:
        (height, width) bool mask. Triangles with a non-finite corner are skipped.
    """
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 3 or uv.shape[1:] != (3, 2):
        raise ValueError(f"uv: expected shape (triangle, 3, 2), got {uv.shape}")
    uv = uv[np.all(np.isfinite(uv), axis=(1, 2))]
    mask = np.zeros((height, width), dtype=bool)
    lo = np.maximum(np.ceil(uv.min(axis=1)), 0).astype(np.int64)  # (T, 2) first pixel centre inside the box
    hi = np.minimum(np.floor(uv.max(axis=1)), [width - 1, height - 1]).astype(np.int64)
    n = np.maximum(hi - lo + 1, 0)  # (T, 2)
    count = n[:, 0] * n[:, 1]
    total = int(count.sum())
    if total == 0:
        return mask
    tri = np.repeat(np.arange(uv.shape[0]), count)
    local = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    px = lo[tri, 0] + local % n[tri, 0]
    py = lo[tri, 1] + local // n[tri, 0]
    a, b, c = uv[tri, 0], uv[tri, 1], uv[tri, 2]

    def edge(p0, p1):  # signed area of (p0, p1, pixel)
        return (p1[:, 0] - p0[:, 0]) * (py - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (px - p0[:, 0])

    e0, e1, e2 = edge(a, b), edge(b, c), edge(c, a)
    inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
    mask[py[inside], px[inside]] = True
    return mask

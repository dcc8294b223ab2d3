"""Mesh and point-cloud files: the one PLY code path (open3d), plus a small OBJ writer.

Lengths are written as given (the caller converts units). Point clouds go through open3d's tensor I/O, which keeps
the dtype of the arrays (float32 is stored as PLY ``float``, float64 as ``double``, and read back as such); meshes
through its legacy mesh I/O, which stores and reads vertices as ``double`` (exact for float32 input; the tensor
mesh reader would return float32). Errors name the file and what is wrong with it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MESH_FORMATS = (".ply", ".obj")


def _o3d():
    import open3d as o3d

    return o3d


def _quiet():
    """open3d logs its own warnings for unreadable files; our errors say the same, naming the file."""
    o3d = _o3d()
    return o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)


def _check_ply(path: Path, what: str) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: {what} file not found")
    if path.suffix.lower() != ".ply":
        raise ValueError(f"{path}: expected a .ply {what} file, got {path.suffix or 'no suffix'!r}")


def _as_points(name: str, path: Path, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{path}: {name} must be (N, 3), got shape {a.shape}")
    return np.ascontiguousarray(a if a.dtype in (np.float32, np.float64) else a.astype(np.float64))


# ------------------------------------------------------------------------------------------------ meshes
def write_mesh(path: str | Path, verts: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh, format from the suffix (.ply via open3d, .obj as text).

    Args:
        verts: (V, 3) lengths as they should appear in the file (the project writes metres).
        faces: (T, 3) vertex indices, counter-clockwise seen from outside.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_FORMATS:
        raise ValueError(f"{path}: unknown mesh format {path.suffix!r} (use .ply or .obj)")
    verts = _as_points("verts", path, verts)
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{path}: faces must be (T, 3), got shape {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError(f"{path}: faces index vertices {faces.min()}..{faces.max()}, the mesh has {len(verts)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".obj":  # open3d's OBJ writer adds normals and materials; this is the plain geometry
        with path.open("w") as fh:
            fh.write("# totalcapture mesh, metres\n")
            np.savetxt(fh, verts.astype(np.float64), fmt="v %.6f %.6f %.6f")
            np.savetxt(fh, faces + 1, fmt="f %d %d %d")
        return
    o3d = _o3d()
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts.astype(np.float64)), o3d.utility.Vector3iVector(faces.astype(np.int32))
    )
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False):
        raise OSError(f"{path}: could not write mesh")


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY triangle mesh: verts (V, 3) float64 and faces (T, 3) int64."""
    path = Path(path)
    _check_ply(path, "mesh")
    o3d = _o3d()
    with _quiet():
        mesh = o3d.io.read_triangle_mesh(str(path))
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    if verts.shape[0] == 0:
        raise ValueError(f"{path}: empty or unreadable mesh (no vertices)")
    return verts, np.asarray(mesh.triangles, dtype=np.int64)


# ------------------------------------------------------------------------------------------------ point clouds
def write_point_cloud(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Write a binary PLY point cloud.

    Args:
        points: (N, 3) lengths as they should appear in the file; float32 is stored as PLY float.
        normals: (N, 3) unit normals, or None.
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"{path}: point clouds are written as .ply, got {path.suffix or 'no suffix'!r}")
    points = _as_points("points", path, points)
    o3d = _o3d()
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points))
    if normals is not None:
        normals = _as_points("normals", path, normals)
        if normals.shape != points.shape:
            raise ValueError(f"{path}: normals {normals.shape} and points {points.shape} differ in shape")
        cloud.point.normals = o3d.core.Tensor(normals)
    path.parent.mkdir(parents=True, exist_ok=True)
    if points.shape[0] == 0:  # open3d refuses to write an empty cloud; an empty PLY says "nothing seen" on disk
        kind = "float" if points.dtype == np.float32 else "double"
        names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
        header = ["ply", "format binary_little_endian 1.0", "element vertex 0"]
        path.write_text("\n".join(header + [f"property {kind} {n}" for n in names] + ["end_header", ""]))
        return
    if not o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False):
        raise OSError(f"{path}: could not write point cloud")


def read_point_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY point cloud (or a mesh's vertices): points (N, 3) float64 in file units, normals (N, 3) float64
    or None when the file has none."""
    path = Path(path)
    _check_ply(path, "point cloud")
    o3d = _o3d()
    with _quiet():
        cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point or cloud.point.positions.shape[0] == 0:
        raise ValueError(f"{path}: empty or unreadable point cloud (no vertices)")
    points = cloud.point.positions.numpy().astype(np.float64)
    normals = cloud.point.normals.numpy().astype(np.float64) if "normals" in cloud.point else None
    return points, normals

"""Mesh files (PLY via open3d, OBJ written directly)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_mesh(path: str | Path, verts: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh (OBJ via numpy, PLY via open3d): verts (V, 3) metres, faces (T, 3); format from the suffix (.ply or .obj)."""
    path = Path(path)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if path.suffix == ".obj":
        with path.open("w") as fh:
            fh.write("# totalcapture mesh, metres\n")
            np.savetxt(fh, verts, fmt="v %.6f %.6f %.6f")
            np.savetxt(fh, faces + 1, fmt="f %d %d %d")
        return
    if path.suffix != ".ply":
        raise ValueError(f"{path}: unknown mesh format {path.suffix!r} (use .ply or .obj)")
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
    if not o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False):
        raise OSError(f"{path}: could not write mesh")


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh: returns verts (V, 3) float64 and faces (T, 3) int64."""
    import open3d as o3d

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: mesh file not found")
    mesh = o3d.io.read_triangle_mesh(str(path))
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    if verts.shape[0] == 0:
        raise ValueError(f"{path}: empty or unreadable mesh")
    return verts, np.asarray(mesh.triangles, dtype=np.int64)

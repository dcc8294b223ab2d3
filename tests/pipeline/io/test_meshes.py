"""The one PLY / mesh code path: round trips, dtypes kept, errors that name the file."""

from __future__ import annotations

import numpy as np
import pytest
from totalcapture.pipeline.engine.errors import FrameError
from totalcapture.pipeline.io.meshes import read_mesh, read_point_cloud, write_mesh, write_point_cloud
from totalcapture.pipeline.io.panoptic import read_pointcloud, write_pointcloud

VERTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.1234567891, 0.5, 2.0]])
FACES = np.array([[0, 1, 2], [1, 3, 2]])


def test_mesh_round_trip_ply_exact(tmp_path):
    write_mesh(tmp_path / "m.ply", VERTS, FACES)
    v, f = read_mesh(tmp_path / "m.ply")
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert np.array_equal(v, VERTS) and np.array_equal(f, FACES)
    write_mesh(tmp_path / "m32.ply", VERTS.astype(np.float32), FACES)
    assert np.array_equal(read_mesh(tmp_path / "m32.ply")[0], VERTS.astype(np.float32).astype(np.float64))


def test_obj_is_plain_text(tmp_path):
    write_mesh(tmp_path / "m.obj", VERTS, FACES)
    lines = (tmp_path / "m.obj").read_text().splitlines()
    assert lines[0].startswith("#") and lines[1] == "v 0.000000 0.000000 0.000000" and lines[-1] == "f 2 4 3"


def test_point_cloud_round_trip_keeps_float32(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    nrm = rng.normal(size=(50, 3)).astype(np.float32)
    write_point_cloud(tmp_path / "c.ply", pts, nrm)
    assert b"property float x" in (tmp_path / "c.ply").read_bytes()[:400]
    p, n = read_point_cloud(tmp_path / "c.ply")
    assert np.array_equal(p, pts.astype(np.float64)) and np.array_equal(n, nrm.astype(np.float64))
    write_point_cloud(tmp_path / "no_normals.ply", pts)
    assert read_point_cloud(tmp_path / "no_normals.ply")[1] is None
    write_point_cloud(tmp_path / "empty.ply", pts[:0], nrm[:0])  # a frame where nothing was seen
    with pytest.raises(ValueError, match=r"empty\.ply: empty or unreadable point cloud"):
        read_point_cloud(tmp_path / "empty.ply")


def test_panoptic_cloud_units(tmp_path):
    pts = np.array([[0.5, -1.0, 0.25], [1.0, 2.0, 3.0]])
    write_pointcloud(tmp_path / "c.ply", pts, None, 0.01)
    raw, _ = read_point_cloud(tmp_path / "c.ply")
    np.testing.assert_allclose(raw, pts * 100)
    back, nrm = read_pointcloud(tmp_path / "c.ply", 0.01)
    np.testing.assert_allclose(back, pts) and nrm is None


def test_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.ply: mesh file not found"):
        read_mesh(tmp_path / "nope.ply")
    with pytest.raises(FrameError, match=r"nope\.ply: point cloud file not found"):
        read_pointcloud(tmp_path / "nope.ply", 0.01)
    (tmp_path / "bad.ply").write_text("not a ply file")
    with pytest.raises(ValueError, match=r"bad\.ply: empty or unreadable point cloud"):
        read_point_cloud(tmp_path / "bad.ply")
    with pytest.raises(FrameError, match=r"bad\.ply: empty or unreadable point cloud"):
        read_pointcloud(tmp_path / "bad.ply", 0.01)
    with pytest.raises(ValueError, match=r"bad\.ply: empty or unreadable mesh"):
        read_mesh(tmp_path / "bad.ply")
    with pytest.raises(ValueError, match=r"m\.stl: unknown mesh format '\.stl'"):
        write_mesh(tmp_path / "m.stl", VERTS, FACES)
    with pytest.raises(ValueError, match=r"m\.ply: faces index vertices 0\.\.7, the mesh has 4"):
        write_mesh(tmp_path / "m.ply", VERTS, np.array([[0, 1, 7]]))
    with pytest.raises(ValueError, match=r"c\.ply: normals \(1, 3\) and points \(4, 3\) differ"):
        write_point_cloud(tmp_path / "c.ply", VERTS, VERTS[:1])

"""The prepared point clouds a process keeps for `pointcloud`'s derived outputs (issue 26): every fit and flow
stage reads a frame's cloud, prepared once."""

import numpy as np


def _sequence_with_clouds(tmp_path):
    from totalcapture.pipeline.io.layout import pointcloud_file as pointcloud_path
    from totalcapture.pipeline.io.panoptic import discover_sequence, write_pointcloud
    from totalcapture.pipeline.sim.stick_sample import write_sample

    seq = write_sample(tmp_path / "seq", n_frames=2, n_views=3, width=160, height=90)
    rng = np.random.default_rng(0)
    for f in range(2):
        pts = rng.normal([0.0, 1.0, 0.0], [0.2, 0.5, 0.2], (3000, 3))
        nrm = rng.normal(size=(3000, 3))
        write_pointcloud(pointcloud_path(seq, f), pts, nrm / np.linalg.norm(nrm, axis=1, keepdims=True), 0.01)
    return seq, discover_sequence(seq)


def test_a_cloud_is_prepared_once_per_process_and_again_when_its_file_changes(tmp_path):
    from totalcapture.pipeline.engine.graph import RunContext
    from totalcapture.pipeline.io.layout import pointcloud_file as pointcloud_path
    from totalcapture.pipeline.stages import sources
    from totalcapture.schemas.config import PointcloudConfig

    seq, manifest = _sequence_with_clouds(tmp_path)
    assert manifest.modalities.ptclouds
    config = PointcloudConfig()
    ctx = RunContext(manifest, str(tmp_path / "store.zarr"))
    computed = sources.pointcloud_frame(manifest, 1, config)
    assert int(computed["count"]) > 0
    sources._CLOUDS.clear()
    first = sources.derive_cloud({"count": computed["count"]}, ctx, 1, config)
    again = sources.derive_cloud({"count": computed["count"]}, ctx, 1, config)
    assert (sources._CLOUDS.hits, sources._CLOUDS.misses) == (1, 1)
    for name in ("points", "normals"):  # the same bits as the stage computed, shared read-only
        np.testing.assert_array_equal(first[name], computed[name])
        assert again[name] is not first[name] and np.shares_memory(again[name], first[name])
        assert not first[name].flags.writeable
    other = PointcloudConfig(voxel_size=2 * config.voxel_size)  # another config is another preparation
    np.testing.assert_array_equal(
        sources.derive_cloud({"count": computed["count"]}, ctx, 1, other)["points"],
        sources.pointcloud_frame(manifest, 1, other)["points"],
    )
    assert sources._CLOUDS.misses == 2
    path = pointcloud_path(seq, 1)
    path.write_bytes(pointcloud_path(seq, 0).read_bytes())  # a new file: prepared again
    new = sources.derive_cloud({"count": computed["count"]}, ctx, 1, config)
    assert sources._CLOUDS.misses == 3
    np.testing.assert_array_equal(new["points"], sources.pointcloud_frame(manifest, 0, config)["points"])

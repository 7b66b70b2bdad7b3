"""The faster paths of `recon run` give the outputs of the plain ones (issue 16).

Each check compares against an independent computation: per-voxel sums in a Python loop, an
independent PNG decoder (Pillow) and the plain zlib-level-1 encoding, ``np.save`` of the stacked
maps, and an Open3D grid fed with copied tensors.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from pipelines.run_sinks import DepthSink, depth_to_png, expected_depth_maps, write_depth_png
from recon.pointcloud import PointCloud, VoxelCloudAccumulator, sum_by_group, voxel_downsample


def _cloud(n: int, seed: int = 0) -> PointCloud:
    rng = np.random.default_rng(seed)
    pts = rng.normal(0.0, 2.0, (n, 3)).astype(np.float32)  # many points per unit voxel
    return PointCloud(pts, rng.random((n, 3), dtype=np.float32))


def _loop_means(cloud: PointCloud, voxel: float) -> dict:
    """voxel (i, j, k) -> (mean point, mean colour): float64 sums in point order, by hand."""
    acc: dict = {}
    for p, c in zip(cloud.points.astype(np.float64), cloud.colors.astype(np.float64)):
        key = tuple(np.floor(p.astype(np.float32) / np.float32(voxel)).astype(np.int64))
        s = acc.setdefault(key, [np.zeros(3), np.zeros(3), 0])
        s[0] += p
        s[1] += c
        s[2] += 1
    return {k: (s[0] / s[2], s[1] / s[2]) for k, s in acc.items()}


def test_sum_by_group_equals_add_at_and_a_loop():
    rng = np.random.default_rng(1)
    group = rng.integers(0, 7, 500)
    values = rng.normal(size=(500, 3))
    ref = np.zeros((7, 3))
    np.add.at(ref, group, values)
    assert np.array_equal(sum_by_group(group, values, 7), ref)  # same order of additions: bit for bit
    loop = [sum((values[i, 0] for i in range(500) if group[i] == g), 0.0) for g in range(7)]
    assert np.array_equal(sum_by_group(group, values[:, 0], 7), np.asarray(loop))
    assert sum_by_group(np.array([0, 0]), np.ones(2), 3).tolist() == [2.0, 0.0, 0.0]  # empty groups: 0


def test_voxel_downsample_equals_per_voxel_means():
    cloud, voxel = _cloud(3000), 0.7
    out = voxel_downsample(cloud, voxel)
    ref = _loop_means(cloud, voxel)
    rp = np.stack([v[0] for v in ref.values()]).astype(np.float32)
    rc = np.stack([v[1] for v in ref.values()]).astype(np.float32)
    a, b = np.lexsort(out.points.T), np.lexsort(rp.T)
    assert len(out) == len(ref)
    assert np.array_equal(out.points[a], rp[b]) and np.array_equal(out.colors[a], rc[b])


def test_accumulator_merges_equal_one_downsample():
    clouds = [_cloud(800, seed) for seed in range(5)]
    acc = VoxelCloudAccumulator(0.7, merge_every=1000)  # several merges along the way
    for c in clouds:
        acc.add(c)
    merged = acc.cloud()
    whole = voxel_downsample(PointCloud(np.concatenate([c.points for c in clouds]),
                                        np.concatenate([c.colors for c in clouds])), 0.7)
    a, b = np.lexsort(merged.points.T), np.lexsort(whole.points.T)
    assert len(merged) == len(whole)
    np.testing.assert_allclose(merged.points[a], whole.points[b], rtol=0, atol=1e-5)  # summation order differs
    np.testing.assert_allclose(merged.colors[a], whole.colors[b], rtol=0, atol=1e-6)


def test_depth_png_decodes_to_the_same_pixels(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:64, 0:80]
    depth = (50 + 10 * np.sin(xx / 9.0) + yy / 7.0 + rng.normal(0, 0.05, (64, 80))).astype(np.float32)
    depth[:3, :5] = 0.0  # unknown
    depth[5, 5] = 1e9  # saturates
    steps = depth_to_png(depth, 0.01)
    write_depth_png(tmp_path / "fast.png", steps)
    assert cv2.imwrite(str(tmp_path / "plain.png"), steps, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    fast = cv2.imread(str(tmp_path / "fast.png"), cv2.IMREAD_UNCHANGED)
    assert fast.dtype == np.uint16 and np.array_equal(fast, steps)
    assert np.array_equal(fast, cv2.imread(str(tmp_path / "plain.png"), cv2.IMREAD_UNCHANGED))
    assert np.array_equal(np.asarray(Image.open(tmp_path / "fast.png")).astype(np.uint16), steps)
    assert steps[5, 5] == 65535 and steps[0, 0] == 0


def _sink(tmp_path: Path, expected: int | None = None, frames: int = 4) -> DepthSink:
    plan = SimpleNamespace(scale=SimpleNamespace(units=SimpleNamespace(depth_png_unit=0.01)), size=(16, 12),
                           depth_source="net", frames=frames, runs_depth_on=lambda i: i % 2 == 0)
    staged = SimpleNamespace(path=lambda name: tmp_path / name)
    return DepthSink(plan, staged, expected)


def _maps(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.uniform(1, 100, (12, 16)).astype(np.float32) for _ in range(n)]


@pytest.mark.parametrize("written", [2, 1, 3])  # as predicted, fewer, more
def test_depth_npz_streamed_equals_np_save(tmp_path, written):
    sink = _sink(tmp_path)
    assert sink.expected == 2  # frames 0 and 2 of 4 run DepthNet
    maps = _maps(written)
    for i, d in enumerate(maps):
        sink.consume(SimpleNamespace(index=10 + i, depth=d))
    sink.consume(SimpleNamespace(index=99, depth=None))  # no depth: not written
    sink.finish(tmp_path / "out.npz")
    assert not (tmp_path / "depth.npz").exists() and not list(tmp_path.glob("*.recount"))
    with zipfile.ZipFile(tmp_path / "out.npz") as zf:
        assert zf.testzip() is None  # CRCs right
    with np.load(tmp_path / "out.npz") as z:
        assert z["depth"].dtype == np.float32 and np.array_equal(z["depth"], np.stack(maps))
        assert z["frames"].tolist() == [10 + i for i in range(written)]
    np.savez(tmp_path / "ref.npz", depth=np.stack(maps))
    with np.load(tmp_path / "ref.npz") as ref, np.load(tmp_path / "out.npz") as z:
        assert np.array_equal(ref["depth"], z["depth"])
    assert [p.name for p in sorted((tmp_path / "depth").iterdir())] == [f"{10 + i:06d}.png" for i in range(written)]


def test_depth_sink_close_after_error_leaves_no_open_file(tmp_path):
    sink = _sink(tmp_path)
    sink.consume(SimpleNamespace(index=0, depth=_maps(1)[0]))
    with pytest.raises(ValueError, match="depth map"):
        sink.consume(SimpleNamespace(index=1, depth=np.zeros((3, 3), np.float32)))
    sink.close()
    sink.close()  # idempotent
    assert sink._zip.fp is None


def test_expected_depth_maps_follows_the_plan():
    plan = SimpleNamespace(depth_source="net", frames=9, runs_depth_on=lambda i: i % 4 == 0)
    assert expected_depth_maps(plan) == 3
    assert expected_depth_maps(SimpleNamespace(depth_source="gt", frames=9, runs_depth_on=lambda i: False)) == 9


def test_tsdf_shared_memory_tensors_fuse_like_copied_ones():
    """TSDFVolume.integrate (CPU tensors sharing the arrays' memory) against an Open3D grid fed
    with copies (the previous code path), on three views of a tilted plane: the same mesh."""
    import open3d as o3d
    import open3d.core as o3c

    from recon.fusion import BLOCK_RESOLUTION, TSDFVolume, canonical_mesh, Mesh
    from recon.geometry import invert_transform_np

    H, W = 48, 64
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (60.0 + 0.1 * xx + 0.05 * yy).astype(np.float32)
    image = np.stack([xx / W, yy / H, np.full_like(xx, 0.5, dtype=float)], -1).astype(np.float32)
    poses = [np.eye(4) for _ in range(3)]
    for k, T in enumerate(poses):
        T[0, 3] = 1.5 * k
    depth_before, image_before = depth.copy(), image.copy()
    vol = TSDFVolume(1.0, 5.0, 2000, 150.0)
    for T in poses:
        assert vol.integrate(depth, image, K, T)
    assert np.array_equal(depth, depth_before) and np.array_equal(image, image_before)  # inputs untouched
    mesh = vol.extract_mesh()

    grid = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32),
                                         ((1), (1), (3)), voxel_size=1.0, block_resolution=BLOCK_RESOLUTION,
                                         block_count=2000, device=o3c.Device("CPU:0"))
    Kt = o3c.Tensor(K)
    for T in poses:
        d, c = o3d.t.geometry.Image(o3c.Tensor(depth.copy())), o3d.t.geometry.Image(o3c.Tensor(image.copy()))
        Tcw = o3c.Tensor(invert_transform_np(T))
        blocks = grid.compute_unique_block_coordinates(d, Kt, Tcw, 1.0, 150.0, 5.0)
        grid.integrate(blocks, d, c, Kt, Kt, Tcw, 1.0, 150.0, 5.0)
    ref = grid.extract_triangle_mesh(weight_threshold=2.5)
    ref = canonical_mesh(Mesh(ref.vertex.positions.numpy().astype(np.float32),
                              ref.triangle.indices.numpy().astype(np.int32),
                              np.clip(ref.vertex.colors.numpy().astype(np.float32), 0, 1)))
    assert len(mesh.vertices) > 100
    assert np.array_equal(mesh.vertices, ref.vertices) and np.array_equal(mesh.faces, ref.faces)
    assert np.array_equal(mesh.colors, ref.colors)


def test_tsdf_growing_from_few_blocks_gives_the_same_mesh(monkeypatch):
    """A grid that starts with 8 blocks and grows (Open3D rehashes) fuses the mesh of one that
    starts with room for all."""
    from recon.fusion import TSDFVolume

    H, W = 48, 64
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    yy, xx = np.mgrid[0:H, 0:W]
    rng = np.random.default_rng(4)
    views = []
    for k in range(4):
        depth = (40.0 + 4 * np.sin(xx / 7.0 + k) + 0.1 * yy).astype(np.float32)
        T = np.eye(4)
        T[0, 3] = 6.0 * k
        views.append((depth, rng.random((H, W, 3), dtype=np.float32), T))

    def fuse(initial: int):
        monkeypatch.setattr(TSDFVolume, "INITIAL_BLOCKS", initial)
        vol = TSDFVolume(0.5, 2.0, 5000, 150.0)
        for depth, image, T in views:
            assert vol.integrate(depth, image, K, T)
        return vol

    small, roomy = fuse(8), fuse(5000)
    assert small.active_blocks == roomy.active_blocks > 8  # it had to grow
    a, b = small.extract_mesh(), roomy.extract_mesh()
    assert len(a.vertices) > 100
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.colors, b.colors)

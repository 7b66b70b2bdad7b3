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
    plan = SimpleNamespace(scale=SimpleNamespace(units=SimpleNamespace(depth_png_unit=0.01, png_text={})), size=(16, 12),
                           depth_source="net", frames=frames, runs_depth_on=lambda i: i % 2 == 0)
    staged = SimpleNamespace(path=lambda name: tmp_path / name)
    return DepthSink(plan, staged, expected)


def _est(index: int, depth: np.ndarray | None):
    from pipelines.run_stream import FrameEstimate

    return FrameEstimate(index=index, timestamp=0.0, image=np.zeros((12, 16, 3), np.float32), T_world_cam=np.eye(4),
                         is_keyframe=True, depth=depth)


def _maps(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    return [rng.uniform(1, 100, (12, 16)).astype(np.float32) for _ in range(n)]


@pytest.mark.parametrize("written", [2, 1, 3])  # as predicted, fewer, more
def test_depth_npz_streamed_equals_np_save(tmp_path, written):
    sink = _sink(tmp_path)
    assert sink.expected == 2  # frames 0 and 2 of 4 run DepthNet
    maps = _maps(written)
    for i, d in enumerate(maps):
        sink.consume(_est(10 + i, d))
    sink.consume(_est(99, None))  # no depth: not written
    sink.finish()
    out = tmp_path / "depth.npz"
    assert not list(tmp_path.glob("*.recount"))
    with zipfile.ZipFile(out) as zf:
        assert zf.testzip() is None  # CRCs right
    with np.load(out) as z:
        assert z["depth"].dtype == np.float32 and np.array_equal(z["depth"], np.stack(maps))
        assert z["frames"].tolist() == [10 + i for i in range(written)]
    np.savez(tmp_path / "ref.npz", depth=np.stack(maps))
    with np.load(tmp_path / "ref.npz") as ref, np.load(out) as z:
        assert np.array_equal(ref["depth"], z["depth"])
    assert [p.name for p in sorted((tmp_path / "depth").iterdir())] == [f"{10 + i:06d}.png" for i in range(written)]


def test_depth_sink_close_after_error_leaves_no_open_file(tmp_path):
    sink = _sink(tmp_path)
    sink.consume(_est(0, _maps(1)[0]))
    with pytest.raises(ValueError, match="depth map"):
        sink.consume(_est(1, np.zeros((3, 3), np.float32)))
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


# --------------------------------------------------------------------------- one depth conversion a frame
def test_depth_steps_hand_computed_and_computed_once():
    import dataclasses

    from pipelines.run_stream import FrameEstimate

    depth = np.array([[0.0, np.nan, np.inf, -1.0], [0.0123, 0.0149, 0.0151, 1e9]], np.float32)
    est = FrameEstimate(index=0, timestamp=0.0, image=np.zeros((2, 4, 3), np.float32), T_world_cam=np.eye(4),
                        is_keyframe=True, depth=depth)
    steps = est.depth_steps(0.01)
    assert steps.dtype == np.uint16
    assert steps.tolist() == [[0, 0, 0, 0], [1, 1, 2, 65535]]  # unknown / negative -> 0, saturating
    assert est.depth_steps(0.01) is steps  # once per frame: the PNG and the recording share it
    assert est.depth_steps(0.001).tolist()[1][:3] == [12, 15, 15]
    moved = dataclasses.replace(est, depth=depth * 2)  # a new depth is converted anew
    assert moved.depth_steps(0.01).tolist()[1][:3] == [2, 3, 3]
    assert dataclasses.replace(est, depth=None).depth_steps(0.01) is None


def test_recording_holds_the_depth_pngs_pixels_and_one_static_pinhole(tmp_path):
    """A tiny oracle run: every recorded depth image equals its depth PNG pixel for pixel; the
    camera model is logged once, static, with the run's K; the camera poses equal the trajectory."""
    import json

    import pyarrow as pa
    from rerun.chunk import RrdReader

    from recon.cli import main
    from recon.synth import SynthConfig, generate
    from recon.trajectory import read_tum

    W, H, N = 64, 48, 4
    generate(SynthConfig(frames=N, width=W, height=H, seed=5), tmp_path / "data" / "synthetic" / "t", progress=False)
    out = tmp_path / "out"
    assert main(["run", "--sequence", "synthetic/t", "--data-root", str(tmp_path / "data"), "--out", str(out),
                 "--depth-source", "gt", "--pose-source", "gt", "--voxel-size", "1", "--no-progress",
                 "--no-eval"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    depth_rows, pinholes, poses = {}, [], {}
    for chunk in RrdReader(str(out / "recording.rrd")).store().stream():
        batch = chunk.to_record_batch()
        # the log-time column is a nanosecond timestamp that pyarrow converts only with pandas installed
        rb = {n: batch.column(n).to_pylist() for n in batch.schema.names
              if not pa.types.is_timestamp(batch.schema.field(n).type)}
        if chunk.entity_path == "/world/camera/depth":
            for f, buf, fmt in zip(rb["frame"], rb["DepthImage:buffer"], rb["DepthImage:format"]):
                assert (fmt[0]["width"], fmt[0]["height"]) == (W, H)
                depth_rows[f] = np.frombuffer(bytes(buf[0]), "<u2").reshape(H, W)
        elif chunk.entity_path == "/world/camera" and "Pinhole:image_from_camera" in rb:
            assert chunk.is_static
            pinholes += rb["Pinhole:image_from_camera"]
        elif chunk.entity_path == "/world/camera" and "Transform3D:mat3x3" in rb:
            for f, m, t in zip(rb["frame"], rb["Transform3D:mat3x3"], rb["Transform3D:translation"]):
                poses[f] = (np.asarray(m[0]).reshape(3, 3).T, np.asarray(t[0]))  # rerun: column-major
    assert sorted(depth_rows) == list(range(N))
    for f, steps in depth_rows.items():
        png = cv2.imread(str(out / "depth" / f"{f:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and np.count_nonzero(png) > 0.5 * png.size
        assert np.array_equal(steps, png)
    assert len(pinholes) == 1
    np.testing.assert_allclose(np.asarray(pinholes[0]).reshape(3, 3).T, summary["K"], rtol=0, atol=1e-5)
    _, T = read_tum(out / "trajectory.txt")  # mm
    assert sorted(poses) == list(range(N))
    for f, (R, t) in poses.items():
        np.testing.assert_allclose(R, T[f, :3, :3], atol=1e-6)
        np.testing.assert_allclose(t, T[f, :3, 3], atol=1e-3)


# --------------------------------------------------------------------------- loading without random init
def _tiny_nets(seed: int = 0, **kw):
    import torch

    from nets import NetConfig, Networks

    torch.manual_seed(seed)
    return Networks(NetConfig(width=0.25, **kw))


def _same_networks(a, b) -> None:
    import torch

    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    assert all(torch.equal(sa[k], sb[k]) and sa[k].dtype == sb[k].dtype for k in sa)
    torch.manual_seed(1)
    x, y = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        for da, db in zip(a.depth(x).disp, b.depth(x).disp):
            assert torch.equal(da, db)
        assert torch.equal(a.pose(x, y).axis_angle, b.pose(x, y).axis_angle)
        assert torch.equal(a.of(x, y).flow[0], b.of(x, y).flow[0])


def test_checkpoint_loads_like_a_randomly_initialised_copy(tmp_path):
    """load_networks (no random init before the weights) against the plain way: an initialised
    Networks given the saved state dicts with load_state_dict."""
    import torch

    from nets import Networks
    from recon.checkpoints import load_networks, safe_load, save_checkpoint

    src = _tiny_nets(use_af=False)
    save_checkpoint(tmp_path / "w.ckpt", src, {})
    loaded, _ = load_networks(tmp_path / "w.ckpt")
    plain = Networks(src.config)
    for name, state in safe_load(tmp_path / "w.ckpt")["networks"].items():
        getattr(plain, name).load_state_dict(state, strict=True)
    _same_networks(loaded.eval(), plain.eval())
    _same_networks(loaded, src.eval())
    assert not any(p.is_meta for p in loaded.parameters()) and all(p.requires_grad for p in loaded.parameters())
    assert torch.nn.init.kaiming_normal_.__name__ == "kaiming_normal_"  # the fills are restored


def test_reference_folder_loads_like_the_plain_way(tmp_path):
    import torch

    from recon.checkpoints import load_networks, project_to_reference

    src = _tiny_nets(seed=2).eval()
    states = {n: m.state_dict() for n, m in src.present().items()}
    for fname, data in project_to_reference(states).items():
        torch.save(data, tmp_path / fname)
    loaded, info = load_networks(tmp_path)
    assert info["source"] == "reference"
    _same_networks(loaded, src)


def test_weights_left_unset_only_in_the_building_thread():
    import threading

    import torch

    from nets.model import weights_left_unset

    seen = {}
    with weights_left_unset():
        here = torch.nn.init.ones_(torch.zeros(3))

        def other():
            seen["other"] = torch.nn.init.ones_(torch.zeros(3))

        t = threading.Thread(target=other)
        t.start()
        t.join()
    assert here.tolist() == [0.0, 0.0, 0.0]  # skipped here
    assert seen["other"].tolist() == [1.0, 1.0, 1.0]  # another thread's init still runs
    assert torch.nn.init.ones_(torch.zeros(2)).tolist() == [1.0, 1.0]  # restored after


# --------------------------------------------------------------------------- back-projection with cached rays
@pytest.mark.parametrize("step,size", [(1, (20, 14)), (3, (20, 14)), (4, (23, 17))])
def test_pixel_rays_equal_depth_to_world_points_and_closed_form(step, size):
    """PixelRays.world_points: bit for bit depth_to_world_points (hence geometry.backproject's
    products), and within float32 rounding of the pinhole model written out by hand."""
    from pipelines.run_sinks import PixelRays
    from recon.geometry import axis_angle_to_matrix_np, backproject
    from recon.pointcloud import depth_to_world_points

    import torch

    W, H = size
    rng = np.random.default_rng(step)
    depth = rng.uniform(5, 120, (H, W)).astype(np.float32)
    depth[0, :3] = 0.0
    depth[1, 0], depth[2, 0], depth[3, 0] = np.nan, 200.0, 1e-4  # unknown, beyond the cap, below min
    image = rng.random((H, W, 3), dtype=np.float32)
    K = np.array([[31.0, 0, 9.7], [0, 29.0, 6.2], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix_np(np.array([0.2, -0.1, 0.3]))
    T[:3, 3] = [4.0, -2.0, 7.0]
    got = PixelRays(K, (W, H), step).world_points(depth, image, T, 150.0)
    ref = depth_to_world_points(depth, image, K, T, 150.0, step=step)
    assert len(got) == len(ref) > 0
    assert np.array_equal(got.points, ref.points) and np.array_equal(got.colors, ref.colors)

    v, u = np.mgrid[0:H:step, 0:W:step]
    z = depth[::step, ::step].astype(np.float64)
    keep = np.isfinite(z) & (z > 1e-3) & (z <= 150.0)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)[keep]
    world = cam @ T[:3, :3].T + T[:3, 3]
    # float32 output: within a few ulps of the float64 closed form (|p| < ~400 here -> 1e-4)
    np.testing.assert_allclose(got.points, world, rtol=1e-6, atol=1e-4)
    assert np.array_equal(got.colors, image[::step, ::step][keep])
    if step == 1:  # the camera points are exactly geometry.backproject's
        bp = backproject(torch.from_numpy(np.where(keep, z, 0.0))[None, None], torch.from_numpy(K)[None])
        cam_t = bp[0].permute(1, 2, 0).numpy()[keep]
        from recon.geometry import transform_points_np

        assert np.array_equal(transform_points_np(T, cam_t).astype(np.float32), got.points)


def test_pixel_rays_reject_another_size():
    from pipelines.run_sinks import PixelRays

    rays = PixelRays(np.eye(3), (8, 6), 2)
    with pytest.raises(ValueError, match="rays of a"):
        rays.world_points(np.ones((5, 8), np.float32), np.zeros((5, 8, 3), np.float32), np.eye(4), 10.0)


# --------------------------------------------------------------------------- recording images
def test_rgb8_in_place_equals_the_plain_formula():
    from recon.viz import _rgb8

    rng = np.random.default_rng(6)
    x = rng.uniform(-0.2, 1.2, (20, 30, 3)).astype(np.float32)
    x.flat[:256] = (np.arange(256) + 0.5) / 255  # near-halfway cases
    ref = np.clip(np.rint(x * np.float32(255.0)), 0, 255).astype(np.uint8)  # the previous code
    got = _rgb8(x)
    assert got.dtype == np.uint8 and np.array_equal(got, ref)
    # by hand: the float32 product, Python's round (half to even), clipped
    loop = [min(255, max(0, round(float(np.float32(v) * np.float32(255.0))))) for v in x.flat]
    assert got.reshape(-1).tolist() == loop
    assert _rgb8(np.array([[-1.0, 0.0, 1.0, 2.0]])).tolist() == [[0, 0, 255, 255]]


def test_jpeg_bytes_equal_reruns_compress():
    import rerun as rr

    from recon.viz import _image

    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:48, 0:64]
    rgb = np.clip(np.stack([xx * 3, yy * 4, (xx + yy) * 2], -1) + rng.integers(0, 20, (48, 64, 3)), 0, 255)
    rgb = rgb.astype(np.uint8)
    for q in (75, 90):
        ours, theirs = _image(rgb, q), rr.Image(rgb).compress(jpeg_quality=q)
        assert isinstance(ours, rr.EncodedImage)
        assert ours.blob.as_arrow_array().to_pylist() == theirs.blob.as_arrow_array().to_pylist()
    assert isinstance(_image(rgb, None), rr.Image)  # raw when no quality is given

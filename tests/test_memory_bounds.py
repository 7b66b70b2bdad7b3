"""Long inputs in bounded memory (issue 28 item 1): the mechanisms, not the machine's numbers.

* the TSDF's budget (``--block-count``) is real: the hash map never allocates past it (Open3D,
  left alone, doubles its capacity), a frame that does not fit stops the run with the room it
  needed (``--tsdf-full stop``) or evicts the blocks seen longest ago (``evict``); a budget over
  the machine's memory is refused before anything is opened;
* the recording's batched series are sent every ``RecordingSink.FLUSH_EVERY`` frames, and a
  trajectory snapshot holds at most ``PATH_POINTS`` camera centres.

The references are independent of the code under test: a plain Open3D ``VoxelBlockGrid`` fed the
same frames (its candidate blocks per frame, its mesh), closed-form plane geometry, hand-counted
chunks and thinned indices.
"""

from __future__ import annotations

import json

import numpy as np
import pytest


H, W = 48, 64
K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _sweep(n: int, step: float = 16.0, z: float = 80.0):
    """(depth, image, T_world_cam) of a camera sliding along x over the fronto-parallel plane Z = z."""
    rng = np.random.default_rng(0)
    return [(np.full((H, W), z, np.float32), rng.random((H, W, 3), dtype=np.float32), _pose(step * k))
            for k in range(n)]


def _plain_grid_sizes(views, voxel: float = 1.0, trunc: float = 5.0):
    """Open3D's own grid (room for everything) fed ``views``: the blocks it holds after each frame,
    and the grid itself."""
    import open3d as o3d
    import open3d.core as o3c

    from recon.geometry import invert_transform_np

    grid = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32,) * 3, ((1), (1), (3)),
                                         voxel_size=voxel, block_resolution=16, block_count=20000,
                                         device=o3c.Device("CPU:0"))
    Kt, sizes = o3c.Tensor(K), []
    for depth, image, T in views:
        d, c = o3d.t.geometry.Image(o3c.Tensor(depth.copy())), o3d.t.geometry.Image(o3c.Tensor(image.copy()))
        Tcw = o3c.Tensor(invert_transform_np(T))
        blocks = grid.compute_unique_block_coordinates(d, Kt, Tcw, 1.0, 150.0, trunc / voxel)
        grid.integrate(blocks, d, c, Kt, Kt, Tcw, 1.0, 150.0, trunc / voxel)
        sizes.append(int(grid.hashmap().size()))
    return sizes, grid


def test_the_tsdf_never_allocates_past_its_budget_and_stops_with_the_room_it_needs(monkeypatch):
    """The budget holds the plain grid's final blocks plus the one Open3D keeps free: every frame
    fits, the hash map never holds more, the last frames are integrated in chunks, and the mesh is
    the plain grid's. One block less: the frame that reaches it stops, naming what it needed."""
    from recon.fusion import Mesh, TSDFBudgetError, TSDFVolume, canonical_mesh

    monkeypatch.setattr(TSDFVolume, "INITIAL_BLOCKS", 8)  # start small: the grid has to grow
    views = _sweep(10)
    sizes, plain = _plain_grid_sizes(views)
    budget = sizes[-1] + 1
    assert budget & (budget - 1)  # not a power of two: doubling from 8 would overshoot it

    vol = TSDFVolume(1.0, 5.0, budget, 150.0)
    for depth, image, T in views:
        assert vol.integrate(depth, image, K, T)
        assert vol.capacity <= budget
    assert vol.active_blocks == sizes[-1] and vol.capacity == budget
    ref = plain.extract_triangle_mesh(weight_threshold=2.5)
    ref = canonical_mesh(Mesh(ref.vertex.positions.numpy().astype(np.float32),
                              ref.triangle.indices.numpy().astype(np.int32),
                              np.clip(ref.vertex.colors.numpy().astype(np.float32), 0, 1)))
    mesh = vol.extract_mesh()
    assert len(mesh.faces) > 100
    assert np.array_equal(mesh.vertices, ref.vertices) and np.array_equal(mesh.faces, ref.faces)
    assert np.array_equal(mesh.colors, ref.colors)

    tight = TSDFVolume(1.0, 5.0, budget - 1, 150.0)
    for k, (depth, image, T) in enumerate(views[:-1]):
        assert tight.integrate(depth, image, K, T)
        assert tight.capacity <= budget - 1
    with pytest.raises(TSDFBudgetError, match="--block-count") as err:
        depth, image, T = views[-1]
        tight.integrate(depth, image, K, T)
    assert err.value.needed == budget and err.value.budget == budget - 1
    assert f"needs {sizes[-1]} voxel blocks ({sizes[-2]} held + {sizes[-1] - sizes[-2]} new" in str(err.value)
    assert f"at least {budget}" in str(err.value)
    assert tight.capacity <= budget - 1 and tight.active_blocks == sizes[-2]


def test_evict_mode_keeps_the_recent_scene_within_the_budget_and_reuses_no_stale_voxels():
    """Out along x over Z = 80 mm, then back over Z = 90 mm: the budget holds a few frames, so the
    blocks of the way out are evicted (oldest first). Where the camera started, the mesh is the
    plane of the way back only: an evicted block's voxels, reused by Open3D as they are, would
    put back part of the old plane."""
    from recon.fusion import TSDFVolume

    out = _sweep(14)
    back = [(np.full((H, W), 90.0, np.float32), image, T) for _, image, T in reversed(_sweep(14))]
    budget = 150
    vol = TSDFVolume(1.0, 5.0, budget, 150.0, on_full="evict")
    for depth, image, T in out + back:
        assert vol.integrate(depth, image, K, T)
        assert vol.capacity <= budget and vol.active_blocks <= budget
    assert vol.evicted > 0
    mesh = vol.extract_mesh(min_weight=1)
    v = mesh.vertices
    start = v[:, 0] < 40.0  # seen from the first and the last camera (x = 0) only
    assert start.sum() > 100
    assert np.abs(v[start, 2] - 90.0).max() < 0.2  # closed form: the plane Z = 90 mm


def test_a_tsdf_over_its_budget_stops_the_run_with_one_line_and_no_output(tmp_path, capsys):
    from recon.cli import main
    from recon.synth import SynthConfig, generate

    generate(SynthConfig(frames=6, width=64, height=48, seed=2), tmp_path / "data" / "synthetic" / "t",
             progress=False)
    out = tmp_path / "out"
    base = ["run", "--sequence", "synthetic/t", "--data-root", str(tmp_path / "data"), "--depth-source", "gt",
            "--pose-source", "gt", "--voxel-size", "1", "--no-progress", "--no-eval", "--no-recording"]
    assert main([*base, "--out", str(out), "--block-count", "4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--block-count" in err[0] and "voxel blocks" in err[0] and "frame 0 of 6" in err[0]
    assert not out.exists()  # the run made the folder and took it away again

    ok = tmp_path / "evict"
    assert main([*base, "--out", str(ok), "--block-count", "50", "--tsdf-full", "evict"]) == 0
    fusion = json.loads((ok / "summary.json").read_text())["fusion"]
    assert fusion["on_full"] == "evict" and fusion["block_count"] == 50 and fusion["evicted_blocks"] > 0
    assert fusion["allocated_blocks"] <= 50 and fusion["active_blocks"] < 50
    assert fusion["budget_mib"] == pytest.approx(50 * 16 ** 3 * 20 / 2 ** 20, abs=0.05)


def test_a_budget_over_the_machine_memory_is_refused_up_front(tmp_path, capsys, monkeypatch):
    import recon.fusion
    from recon.cli import main
    from recon.synth import SynthConfig, generate

    generate(SynthConfig(frames=3, width=64, height=48, seed=2), tmp_path / "data" / "synthetic" / "t",
             progress=False)
    monkeypatch.setattr(recon.fusion, "physical_memory_bytes", lambda: 1 << 30)  # a 1 GiB machine
    base = ["run", "--sequence", "synthetic/t", "--data-root", str(tmp_path / "data"), "--depth-source", "gt",
            "--no-progress", "--no-eval", "--no-recording"]
    out = tmp_path / "out"
    # 20,000 blocks x 16^3 voxels x 20 bytes = 1.53 GiB > 1 GiB
    assert main([*base, "--pose-source", "gt", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--block-count 20000" in err[0] and "1.5 GiB" in err[0] and "1.0 GiB" in err[0]
    assert not out.exists()
    # 8,000 blocks = 0.61 GiB fit once, not twice (ICP tracking keeps a second TSDF of the same budget)
    assert main([*base, "--pose-source", "gt", "--out", str(out), "--block-count", "8000"]) == 0
    assert main([*base, "--weights", "demo", "--tracking", "icp", "--out", str(tmp_path / "icp"),
                 "--block-count", "8000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "1.2 GiB" in err[0] and "2 TSDFs" in err[0]
    assert not (tmp_path / "icp").exists()


# --------------------------------------------------------------------------- the recording
def test_thinned_keeps_the_ends_and_at_most_the_limit():
    from recon.viz import thinned

    a = np.arange(10)
    assert thinned(a, 4).tolist() == [0, 3, 6, 9]  # step ceil(9 / 3) = 3
    assert thinned(np.arange(11), 4).tolist() == [0, 4, 8, 10]  # step ceil(10 / 3) = 4, then the last
    assert thinned(a, 10) is not None and thinned(a, 10).tolist() == a.tolist()
    assert thinned(np.arange(2001), 2000).tolist()[-3:] == [1996, 1998, 2000]
    assert all(len(thinned(np.arange(n), m)) <= m for n in range(1, 60) for m in range(2, 12))


def test_the_recording_sends_its_batches_every_flush_every_frames(tmp_path, monkeypatch):
    """24 frames, a batch every 5: the camera poses arrive in 5 chunks (frames 0-4, ..., 20-23),
    every frame once; the trajectory snapshots (every 10th keyframe, and the last frame) hold at
    most PATH_POINTS = 4 centres, evenly thinned, the last all 24: those of trajectory.txt."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    from pipelines.run_sinks import RecordingSink
    from recon.cli import main
    from recon.synth import SynthConfig, generate
    from recon.trajectory import read_tum

    from recon import viz

    monkeypatch.setattr(RecordingSink, "FLUSH_EVERY", 5)
    monkeypatch.setattr(RecordingSink, "PATH_POINTS", 4)
    drained, drain = [], viz.drain
    monkeypatch.setattr(viz, "drain", lambda rec: (drained.append(1), drain(rec)))
    N = 24
    generate(SynthConfig(frames=N, width=64, height=48, seed=3), tmp_path / "data" / "synthetic" / "t",
             progress=False)
    out = tmp_path / "out"
    assert main(["run", "--sequence", "synthetic/t", "--data-root", str(tmp_path / "data"), "--out", str(out),
                 "--depth-source", "gt", "--pose-source", "gt", "--voxel-size", "1", "--no-progress",
                 "--no-eval"]) == 0
    pose_chunks, pose_frames, paths = [], [], {}
    for chunk in RrdReader(str(out / "recording.rrd")).store().stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        rb = {n: batch.column(n).to_pylist() for n in batch.schema.names
              if not pa.types.is_timestamp(batch.schema.field(n).type)}
        if chunk.entity_path == "/world/camera" and "Transform3D:translation" in rb:
            pose_chunks.append(sorted(rb["frame"]))
            pose_frames += rb["frame"]
        elif chunk.entity_path == "/world/trajectory":
            for f, strips in zip(rb["frame"], rb["LineStrips3D:strips"]):
                paths[f] = np.asarray(strips[0], np.float64)
    assert len(drained) == N // 5  # rerun's queues drained at every bound (and closed at the end)
    assert sorted(pose_chunks) == [list(range(a, min(a + 5, N))) for a in range(0, N, 5)]
    assert sorted(pose_frames) == list(range(N))
    _, T = read_tum(out / "trajectory.txt")  # mm (the run's units)
    centres = T[:, :3, 3]
    assert sorted(paths) == [0, 10, 20, N - 1]
    np.testing.assert_allclose(paths[0], centres[:1], atol=1e-3)
    np.testing.assert_allclose(paths[10], centres[[0, 4, 8, 10]], atol=1e-3)  # step ceil(10 / 3) = 4
    np.testing.assert_allclose(paths[20], centres[[0, 7, 14, 20]], atol=1e-3)  # step ceil(20 / 3) = 7
    np.testing.assert_allclose(paths[N - 1], centres, atol=1e-3)  # the whole path at the end


# --------------------------------------------------------------------------- the consistency check
def test_pooled_errors_give_numpys_median_and_share(monkeypatch):
    """Odd and even counts, ties, zeros, -0.0, values across many octaves and read in small chunks:
    the median and the share are numpy's on the concatenation, bit for bit."""
    from recon.quality import CONSISTENCY_THRESHOLD, PooledErrors

    monkeypatch.setattr(PooledErrors, "CHUNK", 7)
    rng = np.random.default_rng(5)
    parts = [rng.exponential(0.03, 101).astype(np.float32), np.zeros(40, np.float32),
             np.full(13, 0.05, np.float32), np.array([-0.0, np.nan, np.inf], np.float32),
             (10.0 ** rng.uniform(-8, 3, 57)).astype(np.float32)]
    for n_parts in range(1, len(parts) + 1):
        pooled = PooledErrors()
        for p in parts[:n_parts]:
            pooled.add(p)
        ref = np.concatenate(parts[:n_parts]).astype(np.float64)
        ref = ref[np.isfinite(ref)]
        median, share, count = pooled.stats()
        assert count == ref.size
        assert median == float(np.median(ref)) and share == float(np.mean(ref <= CONSISTENCY_THRESHOLD))
        pooled.close()
    assert PooledErrors().stats()[2] == 0


def test_the_consistency_sink_holds_two_frames_errors_and_reports_what_holding_all_gave():
    """A 12-keyframe stream (a tilted plane, slightly wrong depth, a camera sliding along x): at
    most two frames' error maps wait in memory, and the report equals the statistics of every
    error map held until the end (computed here with ``consistency_stats`` on the concatenations)."""
    from types import SimpleNamespace

    from pipelines.run_quality import PIXEL_STEP, ConsistencySink
    from recon import quality as Q

    h, w = 24, 32
    Kc = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    yy, xx = np.mgrid[0:h, 0:w]
    plan = SimpleNamespace(K=Kc, mask=None, frames=12, cfg=SimpleNamespace(fusion=SimpleNamespace(stride=1)))
    sink = ConsistencySink(plan)
    rng = np.random.default_rng(1)
    frames, held = [], {}
    for i in range(12):
        depth = (60.0 + 0.3 * xx + 0.1 * yy) * (1.0 + 0.02 * rng.standard_normal((h, w)))
        frames.append((i, depth, _pose(1.5 * i)))
        sink.consume(SimpleNamespace(index=i, is_keyframe=True, depth=depth, T_world_cam=_pose(1.5 * i)))
        assert len(sink._pending) <= 1 and sum(len(v) for v in sink._pending.values()) <= 2
    st = PIXEL_STEP  # the sink compares every st-th pixel of each axis (K scaled)
    Ks = np.diag([1 / st, 1 / st, 1.0]) @ Kc
    for (i, d_i, T_i), (j, d_j, T_j) in zip(frames[1:], frames[:-1]):  # every pair (12 <= MAX_PAIRS)
        for a, da, Ta, db, Tb in ((i, d_i, T_i, d_j, T_j), (j, d_j, T_j, d_i, T_i)):
            e = Q.depth_consistency_error(da[::st, ::st], db[::st, ::st], Q.relative_motion(Ta, Tb), Ks)
            held.setdefault(a, []).append(e[np.isfinite(e)].astype(np.float32))
    res = sink.result()
    assert res.frames == list(range(12)) and res.pairs == 22
    for f, med, share in zip(res.frames, res.per_frame_median, res.per_frame_share):
        m, s, _ = Q.consistency_stats(np.concatenate(held[f]))
        assert med == round(m, 5) and share == round(s, 4)
    m, s, _ = Q.consistency_stats(np.concatenate([e for f in sorted(held) for e in held[f]]))
    assert res.median == m and res.share == s and 0.0 < s < 1.0
    sink.close()


def test_the_cloud_keeps_the_voxels_of_the_blocks_held():
    from recon.pointcloud import PointCloud, VoxelCloudAccumulator

    acc = VoxelCloudAccumulator(1.0, merge_every=3)
    pts = np.array([[0.5, 0.5, 0.5], [15.5, 3.0, 1.0], [16.5, 0.5, 0.5], [-0.5, 2.0, 2.0], [1.0, 1.0, 40.0]],
                   np.float32)
    acc.add(PointCloud(pts[:2], np.ones((2, 3), np.float32)))
    acc.add(PointCloud(pts[2:], np.ones((3, 3), np.float32)))  # a merge, then more pending
    # blocks of edge 16: (0, 0, 0) holds the first two, (1, 0, 0) the third, (-1, 0, 0) the fourth, (0, 0, 2) the last
    acc.keep_within(np.array([[0, 0, 0], [0, 0, 2]]), 16.0)
    kept = acc.cloud().points
    assert sorted(map(tuple, kept.tolist())) == sorted(map(tuple, pts[[0, 1, 4]].tolist()))


def test_field_of_view_detection_holds_one_native_frame_at_a_time():
    """``--mask auto`` samples 24 frames at the native size: each is shrunk as it is read (the
    frames handed out are tracked by weak references: at most one is alive at a read), and the
    mask is the one detected from the shrunk frames all held."""
    import weakref
    from types import SimpleNamespace

    from recon.data.images import resize_image
    from recon.fov import analysis_size, detect_fov, fov_of_sequence, sample_positions

    class Tracked(np.ndarray):
        pass

    handed, most = [], [0]
    Hn, Wn = 270, 480
    yy, xx = np.mgrid[0:Hn, 0:Wn]
    inside = (xx - 240.0) ** 2 + (yy - 135.0) ** 2 < 120.0 ** 2  # a scope's round view

    def image(i):
        rng = np.random.default_rng(i)
        return np.where(inside[..., None], 0.3 + 0.5 * rng.random((Hn, Wn, 3)), 0.0).astype(np.float32)

    class Seq:
        name = "fake"

        def __len__(self):
            return 100

        def frame(self, i, with_depth=False):
            most[0] = max(most[0], sum(r() is not None for r in handed) + 1)
            img = image(i).view(Tracked)
            handed.append(weakref.ref(img))
            return SimpleNamespace(image=img)

    fov = fov_of_sequence(Seq(), 100)
    assert most[0] == 1
    positions = sample_positions(100)
    assert len(positions) > 5
    small = analysis_size((Wn, Hn))
    ref = detect_fov(np.stack([resize_image(image(i), small) for i in positions]), (Wn, Hn),
                     source=f"detected on {len(positions)} frames")
    assert fov.shape == ref.shape == "circle" and np.array_equal(fov.mask, ref.mask)

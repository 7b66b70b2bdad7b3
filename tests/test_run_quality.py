"""pipelines.run_quality: the run's depth consistency over a frame stream (hand-built: a plane at
known depth, a camera moving by a known translation), and the quality block in a recording."""

from types import SimpleNamespace

import numpy as np
import pytest

from pipelines.run_quality import ConsistencySink, run_quality
from pipelines.run_stream import FrameEstimate
from recon import quality as Q
from recon.tracking import TrackingSummary

H, W = 24, 32
K = np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])


def _plan(frames: int, mask=None):
    return SimpleNamespace(K=K, frames=frames, mask=mask, cfg=SimpleNamespace(fusion=SimpleNamespace(stride=1)))


def _stream(n: int, scaled: int | None = None, factor: float = 1.2):
    """Frames of a fronto-parallel plane 50 mm ahead, the camera moving 1 mm along x per frame."""
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = 1.0 * i
        depth = np.full((H, W), 50.0 * (factor if i == scaled else 1.0), np.float32)
        yield FrameEstimate(index=i, timestamp=i / 25, image=np.zeros((H, W, 3), np.float32), T_world_cam=T,
                            is_keyframe=True, depth=depth)


def _consistency(stream, plan):
    sink = ConsistencySink(plan)
    for est in stream:
        sink.consume(est)
    return sink.result()


def test_exact_stream_is_consistent():
    c = _consistency(_stream(6), _plan(6))
    assert c.median == pytest.approx(0.0, abs=1e-9) and c.share == 1.0
    assert c.frames == list(range(6)) and c.pairs == 10  # 5 neighbour pairs, both ways


def test_one_frame_scaled_wrongly_is_flagged():
    c = _consistency(_stream(6, scaled=3), _plan(6))
    med = dict(zip(c.frames, c.per_frame_median))
    assert med[3] == pytest.approx(1 / 6, abs=1e-4)  # |60 - 50| / 60 against both neighbours
    assert med[2] == pytest.approx(0.1, abs=1e-4) and med[4] == pytest.approx(0.1, abs=1e-4)  # 0.2 vs frame 3, 0 vs the other
    assert med[0] == pytest.approx(0.0, abs=1e-9) and med[5] == pytest.approx(0.0, abs=1e-9)
    q = run_quality(_plan(6), c, None, TrackingSummary("photo", frames=6, tracked=5))
    assert q.doubtful_frames == [3] and q.tracked_share == pytest.approx(5 / 6) and q.masked_share == 0.0


def test_mask_and_frames_without_depth():
    mask = np.ones((H, W), bool)
    mask[:, :8] = False
    ests = list(_stream(4))
    ests[1].depth = None  # not a depth frame: skipped, its neighbours are compared with each other
    c = _consistency(ests, _plan(4, mask))
    assert c.frames == [0, 2, 3] and c.share == 1.0
    assert run_quality(_plan(4, mask), c, None, None).masked_share == pytest.approx(0.25)


def test_quality_in_the_recording(tmp_path):
    from recon import viz

    pytest.importorskip("rerun")
    import rerun as rr

    q = Q.Quality(heldout=Q.HeldOutError(0.05, [5], [0.05]),
                  consistency=_consistency(_stream(4, scaled=2), _plan(4)), tracked_share=1.0, masked_share=0.0,
                  doubtful_frames=[2])
    path = tmp_path / "q.rrd"
    rec = viz.open_recording(path)
    viz.log_quality(rec, q)
    viz.close_recording(rec)
    paths = {str(p) for p in rr.chunk.RrdReader(str(path)).store().schema().entity_paths()}
    assert {"/metrics/quality/consistency_error", "/metrics/quality/consistent_share",
            "/metrics/quality/heldout_photometric", "/quality"} <= paths


@pytest.fixture(scope="module")
def synth_clip(tmp_path_factory):
    """24 frames of ``recon synth`` at the demo model's size (no data root needed)."""
    from recon.synth import SynthConfig, generate

    folder = tmp_path_factory.mktemp("synth") / "clip"
    generate(SynthConfig(frames=24, seed=3), folder, progress=False)
    return str(folder)


def _demo_plan(sequence: str, frames: int, **kw):
    from pipelines.run_config import RunConfig
    from pipelines.run_plan import make_plan

    cfg = RunConfig(sequence=sequence, weights="demo", max_frames=frames, precision="fp32", progress=False,
                    verbose=False)
    for k, v in kw.items():
        setattr(cfg.tracking, k, v)
    return make_plan(cfg)


@pytest.mark.parametrize("with_mask", [False, True])
def test_heldout_sink_measures_what_heldout_error_measures(with_mask, synth_clip):
    """The stream-side held-out check (no frame read twice, the stream's own depth where the network
    saw the same pixels) against ``heldout_error`` on a dataset that reads the frames again."""
    import dataclasses

    from pipelines.adapt import WorkingFrames, _datasets, heldout_error
    from pipelines.run_quality import HeldOutSink
    from pipelines.run_stream import estimate_frames

    plan = _demo_plan(synth_clip, 24)
    if with_mask:  # a circular field of view at the working size
        W, H = plan.size
        v, u = np.mgrid[:H, :W]
        plan = dataclasses.replace(plan, mask=(u - W / 2) ** 2 + (v - H / 2) ** 2 < (0.45 * W) ** 2)
    sink = HeldOutSink(plan)
    for est in estimate_frames(plan):
        sink.consume(est)
    got = sink.result()
    _, test = _datasets(WorkingFrames(plan), plan.frames, plan.size, plan.cfg.adaptation.holdout_every, 0)
    want = heldout_error(plan.weights.networks, test, mask=plan.mask)
    assert got.frames == want.frames == [5, 15]
    assert got.per_frame == pytest.approx(want.per_frame, rel=1e-4)
    assert 0 < got.mean < 1


def test_heldout_sink_skips_targets_without_both_neighbours():
    """A held-out target next to a frame skipped as bad is not measured (as ``_datasets`` leaves it out)."""
    from pipelines.run_quality import HeldOutSink

    calls = []
    predictor = SimpleNamespace(device="cpu", depth=lambda x: calls.append("depth"),
                                relative_poses=lambda s, t: calls.append("pose"))
    plan = SimpleNamespace(frames=30, size=(W, H), K=K, mask=None, predictor=predictor,
                           cfg=SimpleNamespace(adaptation=SimpleNamespace(holdout_every=10)))
    sink = HeldOutSink(plan)
    for i in [0, 1, 2, 3, 4, 5, 7, 8]:  # frame 6 skipped: target 5 has no next neighbour
        sink.consume(FrameEstimate(index=i, timestamp=i / 25, image=np.zeros((H, W, 3), np.float32),
                                   T_world_cam=None, is_keyframe=True))
    assert sink._waiting == [] and sink.result() is None and calls == []


def test_heldout_targets_move_to_frames_with_depth():
    from pipelines.run_quality import heldout_targets

    def plan(frames, stride, keyframes_only):
        return SimpleNamespace(frames=frames, cfg=SimpleNamespace(adaptation=SimpleNamespace(holdout_every=10)),
                               runs_depth_on=lambda i: (i % stride == 0) or not keyframes_only)

    assert heldout_targets(plan(40, 1, False)) == {5, 15, 25, 35}  # every frame has depth: the positions
    assert heldout_targets(plan(40, 4, False)) == {5, 15, 25, 35}
    assert heldout_targets(plan(40, 4, True)) == {8, 16, 28, 36}  # the next keyframe of 5, 15, 25, 35
    # 25 has no keyframe at or after it that has a next neighbour (24 < 25, 32 > n - 2 = 28): dropped
    assert heldout_targets(plan(30, 8, True)) == {8, 16}
    # a long run: at most MAX_HELDOUT (100) of its 2,000 positions 5, 15, ...: every 20th, 200 frames apart
    long = sorted(heldout_targets(plan(20000, 1, False)))
    assert len(long) == 100 and long[:2] == [5, 205] and set(np.diff(long)) == {200}


def test_consistency_on_every_second_pixel_keeps_the_statistics(monkeypatch, synth_clip):
    """The sink's quarter of the pixels (``PIXEL_STEP`` 2) against every pixel, on the demo model's
    depth and PoseNet's chained poses on a synthetic clip (real errors, not a hand-built plane)."""
    import pipelines.run_quality as RQ
    from pipelines.run_stream import estimate_frames

    plan = _demo_plan(synth_clip, 16, method="none")  # untracked: the stream chains PoseNet's motions itself
    ests = list(estimate_frames(plan))
    out = {}
    for step in (1, 2):
        monkeypatch.setattr(RQ, "PIXEL_STEP", step)
        out[step] = _consistency(ests, plan)
    full, quarter = out[1], out[2]
    assert quarter.frames == full.frames and quarter.pairs == full.pairs
    assert 0.005 < full.median < 0.5  # the model's depth is not exactly consistent: a real test
    assert quarter.median == pytest.approx(full.median, rel=0.05)
    assert quarter.share == pytest.approx(full.share, abs=0.02)
    assert np.corrcoef(quarter.per_frame_median, full.per_frame_median)[0, 1] > 0.95

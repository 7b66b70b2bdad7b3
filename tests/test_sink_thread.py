"""The sinks on a background thread (``SinkThread``, ``--sink-queue``, issue 16) give the outputs
of the sinks run in turn, keep the frame order, bound their lag, and hand errors back.

The reference for the run-level check is the same run with ``--sink-queue 0`` (the serial
loop, unchanged), compared file by file and, for the recording, entity by entity and row by row.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from pipelines.run_sinks import SinkThread
from recon.errors import ReconError


def test_sink_thread_feeds_in_order_and_bounds_the_lag():
    fed, lag = [], []
    produced = [0]

    def feed(x):
        time.sleep(0.002)  # slower than the producer: the queue fills and ``put`` must block
        lag.append(produced[0] - x)
        fed.append(x)

    worker = SinkThread(feed, depth=3)
    for i in range(40):
        produced[0] = i
        worker.put(i)
    worker.close()
    assert fed == list(range(40))
    # at most the queue (3), the item being fed (1) and the one ``put`` is blocked on (1) ahead
    assert max(lag) <= 3 + 1 and max(lag) >= 2
    assert worker.waited_s > 0.0


def test_sink_thread_reraises_the_feed_error_in_the_producer():
    seen = []

    def feed(x):
        if x == 5:
            raise ReconError("frame 5: broken")
        seen.append(x)

    worker = SinkThread(feed, depth=2)
    with pytest.raises(ReconError, match="frame 5"):
        for i in range(100):
            worker.put(i)
        worker.close()
    assert seen == [0, 1, 2, 3, 4]  # nothing is fed after the error
    assert not worker._thread.is_alive()


def test_sink_thread_abort_stops_without_feeding_the_rest():
    gate, seen = threading.Event(), []

    def feed(x):
        gate.wait(5)
        seen.append(x)

    worker = SinkThread(feed, depth=8)
    for i in range(6):
        worker.put(i)
    gate.set()
    worker.abort()
    assert not worker._thread.is_alive()
    assert len(seen) < 6 and seen == list(range(len(seen)))


def _rows(rrd: Path) -> dict[str, int]:
    """entity path -> rows logged on the ``frame`` timeline (static rows counted apart)."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(rrd)).store().stream():
        key = chunk.entity_path + (" (static)" if chunk.is_static else "")
        rows[key] = rows.get(key, 0) + chunk.num_rows
    return rows


@pytest.fixture(scope="module")
def short_demo(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("data")
    generate(SynthConfig(frames=14, seed=0), root / "synthetic" / "short", progress=False)
    return root


def _run(root: Path, out: Path, *extra: str) -> None:
    from recon.cli import main

    assert main(["run", "--sequence", "synthetic/short", "--data-root", str(root), "--out", str(out),
                 "--no-progress", "--batch-size", "4", *extra]) == 0


def test_overlapped_sinks_write_what_the_serial_loop_writes(short_demo, tmp_path):
    """Demo model, photo tracking, GT evaluation, recording: byte-identical files, the same
    metrics, and a recording with the same rows (the tracking scalars need the tracker's
    diagnostics of their own frame, copied when the frame was queued)."""
    import json

    _run(short_demo, tmp_path / "serial", "--sink-queue", "0")
    _run(short_demo, tmp_path / "thread", "--sink-queue", "3")
    a, b = tmp_path / "serial", tmp_path / "thread"
    for name in ("mesh.ply", "points.ply", "trajectory.txt", "depth.npz"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    pngs = sorted(p.name for p in (a / "depth").iterdir())
    assert len(pngs) == 14 and pngs == sorted(p.name for p in (b / "depth").iterdir())
    assert all((a / "depth" / n).read_bytes() == (b / "depth" / n).read_bytes() for n in pngs)
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["evaluation"] == sb["evaluation"] and sa["tracking"] == sb["tracking"]
    assert sa["settings"]["sink_queue"] == 0 and sb["settings"]["sink_queue"] == 3
    assert sb["timings_s"]["sink_wait"] >= 0.0
    ra, rb = _rows(a / "recording.rrd"), _rows(b / "recording.rrd")
    assert ra == rb
    assert ra.get("/metrics/tracking/fitness", 0) == 14  # one per frame
    # issue 30: time series, camera poses and the trajectory are sent in one batch each, not a chunk a frame
    chunks = _chunks(a / "recording.rrd")
    for entity in ("/metrics/tracking/fitness", "/metrics/tracking/residual", "/metrics/scale_factor",
                   "/world/camera", "/world/trajectory", "/world/keyframes"):
        assert chunks.get(entity) == 1, (entity, chunks)
    assert chunks["/world/camera/image"] <= 2 and ra["/world/camera/image"] == 14  # frames gathered into chunks


def _chunks(rrd: Path) -> dict[str, int]:
    """entity path -> chunks on the ``frame`` timeline (static chunks not counted)."""
    from rerun.chunk import RrdReader

    out: dict[str, int] = {}
    for chunk in RrdReader(str(rrd)).store().stream():
        if not chunk.is_static:
            out[chunk.entity_path] = out.get(chunk.entity_path, 0) + 1
    return out


def test_a_sink_error_on_the_thread_fails_the_run_and_writes_nothing(short_demo, tmp_path, monkeypatch):
    from pipelines import run_sinks
    from recon.cli import main

    real = run_sinks.FusionSink.consume

    def failing(self, est):
        if est.index == 6:
            raise ReconError("frame 6: fusion failed")
        return real(self, est)

    monkeypatch.setattr(run_sinks.FusionSink, "consume", failing)
    out = tmp_path / "failed"
    code = main(["run", "--sequence", "synthetic/short", "--data-root", str(short_demo), "--out", str(out),
                 "--no-progress", "--batch-size", "4", "--sink-queue", "4"])
    assert code == 2
    assert not out.exists() or not any(out.iterdir())


def test_icp_tracking_keeps_the_sinks_in_step(short_demo, tmp_path):
    from pipelines.run_config import RunConfig, TrackingConfig
    from pipelines.run_plan import make_plan

    icp = TrackingConfig(method="icp")
    cfg = RunConfig(sequence="synthetic/short", data_root=str(short_demo), tracking=icp, verbose=False)
    assert make_plan(cfg).sink_queue == 0  # ICP aligns to the TSDF fused so far
    on_cpu = make_plan(RunConfig(sequence="synthetic/short", data_root=str(short_demo), verbose=False,
                                 batch_size=4, device="cpu"))
    assert on_cpu.sink_queue == 0  # the thread would take the networks' cores
    oracle = make_plan(RunConfig(sequence="synthetic/short", data_root=str(short_demo), verbose=False,
                                 batch_size=4, depth_source="gt", pose_source="gt"))
    assert oracle.sink_queue == 8  # no networks: two batches
    with pytest.raises(ReconError, match="--sink-queue 2 with --tracking icp"):
        make_plan(RunConfig(sequence="synthetic/short", data_root=str(short_demo), verbose=False,
                            tracking=icp, sink_queue=2))

"""Benchmark of `recon run`: end-to-end frames/s with the per-stage split, and peak memory.

    .venv/bin/python benchmarks/reconstruct.py                      # 50 and 400 frames
    .venv/bin/python benchmarks/reconstruct.py --lengths 100 --modes net-fast

Each (mode, length) runs in its own subprocess so its peak RSS (``VmHWM`` from
``/proc/self/status``) is its own. Modes:

* ``net-fast``: full-width ResNet-18 DepthNet + PoseNet (random init: speed does not depend on
  the weights), the fast path: DepthNet on keyframes only (``--stride``), PoseNet batched on
  every consecutive pair, fusion and recording on keyframes only, bf16 where the CPU has it.
* ``net``: the default settings (stride 1, DepthNet on every frame), relative scale (no GT used).
* ``oracle``: GT depth and poses (no networks): the cost of reading, fusion, writing and
  recording alone, and the memory of the streaming pipeline itself.

``--engine torch auto auto`` compares inference engines end to end (``RunConfig.engine``).

Baseline measured in the same run: DepthNet + PoseNet alone, fp32, one frame at a time (the
reference implementation's way). Writes JSON to ``benchmarks/results/reconstruct.json``.
The synthetic sequence (320x256) is generated once under the data root and reused.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

CHILD = r"""
import json, os, sys
from pipelines.reconstruct import RunConfig, reconstruct
from recon.config import from_dict
cfg = from_dict(RunConfig, json.loads(sys.argv[1]))
s = reconstruct(cfg)
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
rrd = os.path.join(cfg.out, "recording.rrd")
rrd_mb = os.path.getsize(rrd) / 1e6 if os.path.exists(rrd) else None
compiled = s.to_dict()["compile"]  # {} without --compile
engine = s.to_dict()["engine"]
after_setup = s.frames / max(s.total_s - s.timings_s["setup"] - compiled.get("seconds", 0.0), 1e-9)
print("RESULT " + json.dumps({"frames": s.frames, "keyframes": s.keyframes, "total_s": s.total_s,
                             "frames_per_s": s.frames_per_s, "frames_per_s_after_setup": after_setup,
                             "timings_s": s.timings_s, "compile": compiled, "peak_rss_mib": hwm / 1024.0,
                             "recording_mb": rrd_mb, "engine": engine,
                             "recording_mb_per_keyframe": rrd_mb / s.keyframes if rrd_mb else None}))
"""


def _machine() -> dict:
    import torch

    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    load = os.getloadavg()
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "torch": torch.__version__, "loadavg_at_start": [round(x, 2) for x in load]}


def _baseline(size: tuple[int, int], frames: int = 8) -> dict:
    """DepthNet + PoseNet alone, fp32, batch 1 (the reference's per-frame loop)."""
    import torch

    from nets import NetConfig, Networks

    torch.manual_seed(0)
    nets = Networks(NetConfig(use_af=False, use_of=False)).eval()
    x = torch.rand(frames + 1, 3, size[1], size[0])
    with torch.inference_mode():
        nets.depth(x[:1]); nets.pose(x[1:2], x[:1])  # warm-up
        t0 = time.perf_counter()
        for i in range(frames):
            nets.depth(x[i + 1 : i + 2])
            nets.pose(x[i + 1 : i + 2], x[i : i + 1])
        dt = time.perf_counter() - t0
    return {"what": "DepthNet + PoseNet alone, fp32, batch 1", "frames": frames, "frames_per_s": frames / dt}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lengths", type=int, nargs="+", default=[50, 400])
    ap.add_argument("--modes", nargs="+", default=["net", "net-fast", "oracle"], choices=["net-fast", "net", "oracle"])
    ap.add_argument("--stride", type=int, default=4, help="keyframe stride of the fast path")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--read-ahead", type=int, nargs="+", default=[0, 2],
                    help="RunConfig.read_ahead values to run (e.g. 2 0: with and without the reader thread)")
    ap.add_argument("--data-root", default=None)
    ap.add_argument("--compile", nargs="+", choices=["off", "on"], default=["off"],
                    help="network modes: RunConfig.compile values to run (torch.compile of full batches; the "
                         "compile, ~30-40 s, is inside the run's depth/pose stages)")
    ap.add_argument("--tracking", default=None, help="RunConfig.tracking.method (default: the run's default)")
    ap.add_argument("--track-init", nargs="+", default=["default"], choices=["default", "motion", "posenet"],
                    help="network modes: RunConfig.tracking.init values to run (photo's initial guess)")
    ap.add_argument("--sink-queue", nargs="+", default=["default"],
                    help="RunConfig.sink_queue values to run ('default', or frames; 0 = sinks in turn)")
    ap.add_argument("--with-flow-nets", action="store_true",
                    help="include AFNet/OFNet, so keyframes also log appearance/optical flow to the recording")
    ap.add_argument("--engine", nargs="+", default=["torch"],
                    help="RunConfig.engine values, run in this order (auto: the first run measures, later runs read "
                         "the choice from a fresh $RECON_CACHE shared by this benchmark's runs)")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "reconstruct.json"))
    args = ap.parse_args()

    from nets import NetConfig, Networks
    from recon.checkpoints import save_checkpoint
    from recon.data import resolve_data_root
    from recon.io import write_json_atomic
    from recon.provenance import display_path
    from recon.synth import SynthConfig, generate

    size = (320, 256)
    n_max = max(args.lengths)
    root = resolve_data_root(args.data_root)
    # Reuse any generated benchmark sequence that is long enough (generating 1,000 frames takes minutes).
    existing = sorted((p for p in (root / "synthetic").glob(f"bench-{size[0]}x{size[1]}-*")
                       if (p / "sequence.json").is_file() and p.name.rsplit("-", 1)[-1].isdigit()
                       and int(p.name.rsplit("-", 1)[-1]) >= n_max), key=lambda p: int(p.name.rsplit("-", 1)[-1]))
    seq_dir = existing[0] if existing else root / "synthetic" / f"bench-{size[0]}x{size[1]}-{n_max}"
    if not (seq_dir / "sequence.json").is_file():
        print(f"generating {seq_dir} ({n_max} frames, once) ...", flush=True)
        generate(SynthConfig(frames=n_max, width=size[0], height=size[1], seed=0), seq_dir, progress=True)

    results = {"command": " ".join([Path(sys.executable).name, *sys.argv]), "machine": _machine(),
               "sequence": display_path(seq_dir), "size": list(size), "runs": []}
    results["baseline"] = _baseline(size)
    print(f"baseline: {results['baseline']['frames_per_s']:.2f} frames/s", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = save_checkpoint(Path(tmp) / "random.ckpt",
                               Networks(NetConfig(use_af=args.with_flow_nets, use_of=args.with_flow_nets)), {"data": {"width": size[0], "height": size[1]}})
        os.environ["RECON_CACHE"] = str(Path(tmp) / "cache")  # engine choices and exports: fresh, then shared
        runs = [(m, n, a, c, i, q, e) for m in args.modes for a in args.read_ahead for n in args.lengths
                for c in (["off"] if m == "oracle" else args.compile)
                for i in (["default"] if m == "oracle" else args.track_init) for q in args.sink_queue
                for e in (["torch"] if m == "oracle" else args.engine)]
        for k, (mode, n, ahead, comp, init, sinkq, engine) in enumerate(runs):
            cfg = {"sequence": str(seq_dir), "out": str(Path(tmp) / f"{mode}-{n}-{ahead}-{comp}-{init}-{sinkq}-{engine}-{k}"),
                   "max_frames": n, "progress": False, "verbose": False, "evaluation": {"enabled": False},
                   "batch_size": args.batch_size, "read_ahead": ahead}
            tracking = {"method": args.tracking} if args.tracking else {}
            if init != "default":
                tracking["init"] = init
            if tracking:
                cfg["tracking"] = tracking
            if sinkq != "default":
                cfg["sink_queue"] = int(sinkq)
            if mode != "oracle":
                cfg["compile"] = comp == "on"
                if engine != "torch":
                    cfg["engine"] = engine
            if mode == "oracle":
                cfg.update(depth_source="gt", pose_source="gt", fusion={"stride": args.stride})
            else:
                # The scale mode of a user without GT: relative (the benchmark data has GT).
                cfg.update(weights=str(ckpt), size=list(size), scale={"mode": "relative"})
                if mode == "net-fast":
                    cfg.update(fusion={"stride": args.stride}, depth_on_keyframes_only=True)
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cfg)], cwd=REPO,
                                  capture_output=True, text=True)
            wall = time.perf_counter() - t0
            line = next((l for l in proc.stdout.splitlines() if l.startswith("RESULT ")), None)
            if proc.returncode != 0 or line is None:
                print(proc.stdout[-2000:], proc.stderr[-4000:], file=sys.stderr)
                raise SystemExit(f"{mode} {n}: run failed")
            r = json.loads(line[len("RESULT "):])
            r.update(mode=mode, settings={k: v for k, v in cfg.items() if k not in ("out", "sequence", "weights")},
                     process_wall_s=round(wall, 2))
            results["runs"].append(r)
            print(f"{mode:9s} {n:5d} frames, read-ahead {ahead}, compile {comp}, track-init {init}, sink-queue "
                  f"{sinkq}, engine {engine}: {r['frames_per_s']:.2f} frames/s "
                  f"({r['frames_per_s_after_setup']:.2f} after setup and compiling), peak RSS {r['peak_rss_mib']:.0f} MiB, "
                  f"recording {r['recording_mb']:.1f} MB ({1e3 * r['recording_mb_per_keyframe']:.0f} kB per "
                  f"keyframe), stages {r['timings_s']}", flush=True)
    for mode in args.modes:
        rs = {r["frames"]: r for r in results["runs"] if r["mode"] == mode
              and r["settings"]["read_ahead"] == args.read_ahead[0] and not r["settings"].get("compile")
              and "sink_queue" not in r["settings"] and "init" not in r["settings"].get("tracking", {})
              and "engine" not in r["settings"]}
        if len(rs) >= 2:
            lo, hi = rs[min(rs)], rs[max(rs)]
            results.setdefault("memory_growth", {})[mode] = {
                f"{min(rs)}_frames_mib": lo["peak_rss_mib"], f"{max(rs)}_frames_mib": hi["peak_rss_mib"],
                "ratio": hi["peak_rss_mib"] / lo["peak_rss_mib"]}
    write_json_atomic(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

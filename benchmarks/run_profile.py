"""Per-stage CPU profile of `recon run`: CPU ms per frame of each step outside and inside the networks.

    .venv/bin/python benchmarks/run_profile.py                         # 120 frames, 320x256, default + fast
    .venv/bin/python benchmarks/run_profile.py --baseline-ref HEAD~3   # also the code of an earlier commit,
                                                                      # alternated with this tree's in one run
    .venv/bin/python benchmarks/run_profile.py --baseline-ref A --current-ref B   # two commits

The input is what a user without GT has: a synthetic video (``recon synth --format video``:
``clip.mp4`` + ``K.txt``), relative scale, evaluation off; the networks are the full-width
ResNet-18 DepthNet + PoseNet with random weights (speed does not depend on them). Modes:

* ``default``: ``recon run``'s defaults (DepthNet on every frame, every frame fused and recorded);
* ``fast``: keyframe stride 4 with DepthNet on keyframes only (PoseNet on every pair).

Each run is a child process, so one run's caches and threads do not touch the next. Per stage it
reports, in ms per frame of the sequence (the fast path's fusion/recording run on a quarter of
the frames, and are still divided by all of them):

* ``cpu_ms``: process CPU time (``time.process_time``: every thread of the process; far less
  sensitive than wall time to other processes on a loaded machine);
* ``main_ms``: CPU time of the main thread alone (``time.thread_time``): the difference to
  ``cpu_ms`` is work done by other threads meanwhile (rerun's encoder/writer threads, Open3D's
  and torch's pools);
* ``wall_ms``: wall time, for the record only when the machine is loaded.

Top-level stages are ``pipelines.reconstruct.StageTimer``'s (read, depth, pose, fusion, writing,
recording, ...); sub-steps (``read.decode``, ``fusion.tsdf_integrate``, ...) are measured by
wrapping the functions that do them, inclusive of what they call. A function missing from the
code being profiled (an older commit) is simply not reported. ``--threads`` sets torch's threads
(default 1, so that the network stages' CPU time is not mixed with spinning pool threads).

Writes JSON (command, machine, load average, per run and the per-stage medians over repeats) to
``benchmarks/results/run_profile.json``.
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
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


# --------------------------------------------------------------------------- child: one profiled run
class _Clock:
    """(wall, process CPU, main-thread CPU) seconds now."""

    @staticmethod
    def now() -> tuple[float, float, float]:
        return time.perf_counter(), time.process_time(), time.thread_time()


class Probe:
    """Accumulates (calls, wall, cpu, main-thread cpu) seconds per label."""

    def __init__(self):
        self.stats: dict[str, list[float]] = defaultdict(lambda: [0, 0.0, 0.0, 0.0])
        self.origin = _Clock.now()  # reset just before reconstruct()

    def add(self, label: str, t0: tuple[float, float, float]) -> None:
        t1 = _Clock.now()
        s = self.stats[label]
        s[0] += 1
        for k in range(3):
            s[k + 1] += t1[k] - t0[k]

    def wrap(self, owner, name: str, label: str) -> bool:
        """Replace ``owner.name`` (a function, method or bound method) with a timed version.
        Returns False (and does nothing) when the code being profiled has no such attribute."""
        if owner is None:
            return False
        if isinstance(owner, type):  # the class's own entry (or an inherited one's), not a bound method
            fn = next((c.__dict__[name] for c in owner.__mro__ if name in c.__dict__), None)
        else:
            fn = getattr(owner, name, None)
        if fn is None or isinstance(fn, (staticmethod, classmethod)):
            return False

        def timed(*args, **kwargs):
            t0 = _Clock.now()
            try:
                return fn(*args, **kwargs)
            finally:
                self.add(label, t0)

        setattr(owner, name, timed)
        return True


def _timer_class(probe: Probe):
    """A ``StageTimer`` that also records CPU times (same start/lap interface)."""
    import pipelines.reconstruct as rc

    class CPUStageTimer(rc.StageTimer):
        @staticmethod
        def start():
            return _Clock.now()

        def lap(self, stage: str, t0):
            if isinstance(t0, float):  # reconstruct()'s own start (setup): a wall time; CPU from the run's start
                t0 = (t0, *probe.origin[1:])
            probe.add(stage, t0)
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0[0]
            return _Clock.now()

    return CPUStageTimer


def _instrument(probe: Probe) -> None:
    """Wrap the functions of each sub-step (module-level names are looked up at call time)."""
    import pipelines.reconstruct as rc
    import pipelines.run_sinks as sinks
    import pipelines.run_plan as run_plan
    import pipelines.run_stream as stream
    import nets.model as nets_model
    import recon.checkpoints as checkpoints
    import recon.data.images as images
    import recon.data.intrinsics as intr
    import recon.data.types as types
    import recon.fusion as fusion
    import recon.pointcloud as pc
    import recon.viz as viz
    import rerun as rr

    rc.StageTimer = _timer_class(probe)
    w = probe.wrap
    w(checkpoints, "load_weights", "setup.load_weights")
    w(nets_model.Networks, "__init__", "setup.load_weights.build_networks")
    w(run_plan, "resolve_scale", "setup.scale")  # relative mode: DepthNet on frame 0 (its first call)
    w(images, "resize_image", "read.resize")
    w(getattr(intr, "Undistorter", None) or types.Undistorter, "image", "read.undistort")  # older commits: intrinsics
    w(sinks.FusionSink, "_start", "fusion.start")
    w(sinks.FusionSink, "fuse_depth", "fusion.mask_depth")
    w(fusion.TSDFVolume, "integrate", "fusion.tsdf_integrate")
    w(fusion.TSDFVolume, "extract_mesh", "fusion.extract_mesh")
    w(fusion, "canonical_mesh", "fusion.extract_mesh.canonical")
    w(pc, "depth_to_world_points", "fusion.backproject")  # older code
    w(getattr(sinks, "PixelRays", None), "world_points", "fusion.backproject")  # newer: cached rays
    w(pc.VoxelCloudAccumulator, "add", "fusion.cloud_merge")
    w(pc.VoxelCloudAccumulator, "cloud", "fusion.cloud_final")
    # newer code: converted once per frame in the stream module (shared by the PNG and the recording)
    w(stream, "depth_to_png", "writing.depth_to_uint16") or w(sinks, "depth_to_png", "writing.depth_to_uint16")
    w(sinks, "write_depth_png", "writing.png_encode")  # newer code: encode + write of one PNG
    w(sinks.DepthSink, "consume", "writing.depth_sink")
    w(sinks.DepthSink, "finish", "writing.npz")
    w(pc, "write_ply", "writing.ply")
    w(sinks.TrajectorySink, "finish", "writing.trajectory")
    w(viz, "log_camera", "recording.log_camera")
    w(viz, "log_pinhole", "recording.log_pinhole")  # newer code: once per run
    w(viz, "_rgb8", "recording.rgb8")
    w(rr.Image, "compress", "recording.jpeg")  # older code
    w(viz, "_image", "recording.jpeg")  # newer: Pillow straight from the uint8 frame
    w(viz, "log_points", "recording.log_points")
    w(pc, "voxel_downsample", "recording.downsample")
    w(viz, "log_trajectory", "recording.log_trajectory")
    w(viz, "log_mesh", "recording.log_mesh")
    w(viz, "close_recording", "recording.close")

    make_plan = rc.make_plan

    def plan_and_wrap(cfg):
        plan = make_plan(cfg)
        w(plan.seq, "_load_image", "read.decode")
        if plan.predictor is not None:
            w(plan.predictor, "depth", "depth.network")
            w(plan.predictor, "relative_poses", "pose.network")
        return plan

    rc.make_plan = plan_and_wrap


def child(spec: dict) -> None:
    sys.path.insert(0, spec["code_root"])
    import torch

    torch.set_num_threads(int(spec["threads"]))
    probe = Probe()
    _instrument(probe)
    import pipelines.reconstruct as rc
    from recon.config import from_dict

    cfg = from_dict(rc.RunConfig, spec["cfg"])
    t0 = probe.origin = _Clock.now()
    s = rc.reconstruct(cfg)
    probe.add("total", t0)
    import recon

    out = Path(cfg.out)
    png_bytes = sum(p.stat().st_size for p in (out / "depth").glob("*.png"))
    rrd = out / "recording.rrd"
    hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
    print("RESULT " + json.dumps({"frames": s.frames, "keyframes": s.keyframes, "depth_maps": s.depth_maps,
                                 "mesh_vertices": len(s.mesh.vertices), "points": s.points,
                                 "active_blocks": s.to_dict()["fusion"]["active_blocks"], "peak_rss_mib": round(hwm / 1024, 1), "depth_png_bytes": png_bytes,
                                 "recording_bytes": rrd.stat().st_size if rrd.is_file() else None,
                                 "recon_file": str(Path(recon.__file__).resolve().relative_to(spec["code_root"])),
                                 "stats": probe.stats}))


# --------------------------------------------------------------------------- parent
def _machine(threads: int) -> dict:
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": threads, "python": platform.python_version(),
            "loadavg": [round(x, 2) for x in os.getloadavg()]}


def _per_frame(stats: dict, frames: int) -> dict:
    """label -> {calls, cpu_ms, main_ms, wall_ms} per frame of the sequence."""
    return {k: {"calls": int(v[0]), "wall_ms": round(1e3 * v[1] / frames, 3), "cpu_ms": round(1e3 * v[2] / frames, 3),
                "main_ms": round(1e3 * v[3] / frames, 3)} for k, v in sorted(stats.items())}


def _median_table(runs: list[dict]) -> dict:
    import numpy as np

    labels = sorted({k for r in runs for k in r["per_frame"]})
    out = {}
    for k in labels:
        vals = [r["per_frame"][k] for r in runs if k in r["per_frame"]]
        out[k] = {m: round(float(np.median([v[m] for v in vals])), 3) for m in ("cpu_ms", "main_ms", "wall_ms")}
    return out


def compare_outputs(a: Path, b: Path) -> dict:
    """Whether two runs' outputs agree: decoded depth PNGs and depth.npz arrays equal, and
    trajectory.txt, mesh.ply and points.ply byte-identical (the mesh is canonically ordered)."""
    import cv2
    import numpy as np

    pngs = sorted(p.name for p in (a / "depth").glob("*.png"))
    same_pngs = pngs == sorted(p.name for p in (b / "depth").glob("*.png")) and all(
        np.array_equal(cv2.imread(str(a / "depth" / n), cv2.IMREAD_UNCHANGED),
                       cv2.imread(str(b / "depth" / n), cv2.IMREAD_UNCHANGED)) for n in pngs)
    with np.load(a / "depth.npz") as za, np.load(b / "depth.npz") as zb:
        same_npz = all(np.array_equal(za[k], zb[k]) for k in ("depth", "frames"))
    out = {"depth_png_pixels": bool(same_pngs), "depth_pngs": len(pngs), "depth_npz": bool(same_npz)}
    for name in ("trajectory.txt", "mesh.ply", "points.ply"):
        out[name] = (a / name).read_bytes() == (b / name).read_bytes()
    return out


def _short(ref: str) -> str:
    return subprocess.run(["git", "rev-parse", "--short", ref], cwd=REPO, capture_output=True, text=True,
                          check=True).stdout.strip()


def _extract(ref: str, dest: Path) -> None:
    """The tree of commit ``ref`` into ``dest`` (read-only use of the repository: git archive)."""
    dest.mkdir(parents=True)
    archive = subprocess.run(["git", "archive", ref], cwd=REPO, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--size", default="320x256", help="WxH of the clip and of the run")
    ap.add_argument("--modes", nargs="+", default=["default", "fast"], choices=["default", "fast"])
    ap.add_argument("--stride", type=int, default=4, help="keyframe stride of the fast path")
    ap.add_argument("--threads", type=int, default=1, help="torch threads in the runs")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--baseline-ref", default=None,
                    help="also profile the code of this git commit, alternating with this tree's runs")
    ap.add_argument("--current-ref", default=None,
                    help="profile this git commit as 'current' instead of the working tree (whose other, "
                         "uncommitted edits then stay out of the comparison)")
    ap.add_argument("--tracking", default=None, help="tracking.method of every run (default: each code's own default)")
    ap.add_argument("--precision", default=None,
                    help="precision of every run (default: each code's own auto). fp32 under an ISA cap "
                         "(ONEDNN_MAX_CPU_ISA=AVX2): older code read bf16 from /proc/cpuinfo and would emulate it")
    ap.add_argument("--clip", default=None, help="folder with clip.mp4 + K.txt (default: rendered into a temp folder)")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "run_profile.json"))
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(json.loads(args.child))
        return 0

    sys.path.insert(0, str(REPO))
    from nets import NetConfig, Networks
    from recon.checkpoints import save_checkpoint
    from recon.io import write_json_atomic

    W, H = (int(v) for v in args.size.lower().split("x"))
    results = {"command": " ".join([Path(sys.executable).name, "benchmarks/run_profile.py", *sys.argv[1:]]),
               "machine": _machine(args.threads), "size": [W, H], "frames": args.frames,
               "input": "synthetic video (recon synth --format video: clip.mp4 + K.txt), relative scale, no GT, "
                        "evaluation off; full-width ResNet-18 DepthNet + PoseNet, random weights",
               "units": "ms per frame of the sequence; cpu = process CPU time, main = main-thread CPU time",
               "runs": []}
    with tempfile.TemporaryDirectory(prefix="recon-profile-") as tmp:
        tmp = Path(tmp)
        clip = Path(args.clip) if args.clip else tmp / "clip"
        if not (clip / "clip.mp4").is_file():
            subprocess.run([sys.executable, "-m", "recon", "synth", "--format", "video", "--frames", str(args.frames),
                            "--size", f"{W}x{H}", "--out", str(clip), "--no-progress"], cwd=REPO, check=True)
        import torch

        torch.manual_seed(0)  # the same random networks in every invocation: comparable meshes
        ckpt = save_checkpoint(tmp / "random.ckpt", Networks(NetConfig(use_af=False, use_of=False)),
                               {"data": {"width": W, "height": H}})
        codes = {"current": REPO}
        if args.current_ref:
            cur = _short(args.current_ref)
            _extract(cur, tmp / "current")
            codes = {"current": tmp / "current"}
            results["current_ref"] = cur
        if args.baseline_ref:
            rev = _short(args.baseline_ref)
            _extract(rev, tmp / "baseline")
            codes = {f"baseline {rev}": tmp / "baseline", **codes}
            results["baseline_ref"] = rev
        for rep in range(args.repeats):
            for mode in args.modes:
                for code, root in codes.items():
                    cfg = {"sequence": str(clip / "clip.mp4"), "intrinsics": str(clip / "K.txt"),
                           "weights": str(ckpt), "out": str(tmp / f"out-{code.split()[0]}-{mode}-{rep}"),
                           "max_frames": args.frames,
                           "size": [W, H], "progress": False, "verbose": False,
                           "evaluation": {"enabled": False}, "scale": {"mode": "relative"}}
                    if args.tracking:
                        cfg["tracking"] = {"method": args.tracking}
                    if args.precision:
                        cfg["precision"] = args.precision
                    if mode == "fast":
                        cfg.update(fusion={"stride": args.stride}, depth_on_keyframes_only=True)
                    spec = {"code_root": str(root), "threads": args.threads, "cfg": cfg}
                    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)],
                                          cwd=tmp, capture_output=True, text=True)
                    line = next((l for l in proc.stdout.splitlines() if l.startswith("RESULT ")), None)
                    if proc.returncode != 0 or line is None:
                        print(proc.stdout[-2000:], proc.stderr[-4000:], file=sys.stderr)
                        raise SystemExit(f"{code} {mode}: run failed")
                    r = json.loads(line[len("RESULT "):])
                    per_frame = _per_frame(r.pop("stats"), r["frames"])
                    results["runs"].append({"code": code, "mode": mode, "repeat": rep, **r, "per_frame": per_frame,
                                            "loadavg_after": [round(x, 2) for x in os.getloadavg()]})
                    tot = per_frame["total"]
                    print(f"{code:18s} {mode:8s} rep {rep}: {tot['cpu_ms']:.1f} CPU ms/frame "
                          f"({tot['wall_ms']:.1f} wall), mesh {r['mesh_vertices']} vertices", flush=True)
        if args.baseline_ref:
            results["outputs_equal"] = {f"{mode} rep {rep}": compare_outputs(tmp / f"out-baseline-{mode}-{rep}",
                                                                            tmp / f"out-current-{mode}-{rep}")
                                        for rep in range(args.repeats) for mode in args.modes}
            print("outputs equal to the baseline's:", json.dumps(results["outputs_equal"]), flush=True)
    results["median"] = {f"{code} / {mode}": _median_table([r for r in results["runs"]
                                                            if r["code"] == code and r["mode"] == mode])
                         for code in codes for mode in args.modes}
    results["machine"]["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    write_json_atomic(args.out, results)
    for key, table in results["median"].items():
        print(f"\n{key} (ms/frame: cpu / main thread / wall)")
        for label, v in table.items():
            print(f"  {label:28s} {v['cpu_ms']:8.2f} {v['main_ms']:8.2f} {v['wall_ms']:8.2f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

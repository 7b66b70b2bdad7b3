"""Benchmark of ``recon run --tracking``: trajectory and mesh accuracy, and speed, per method.

    .venv/bin/python benchmarks/tracking.py                    # 4 held-out sequences x {gt, net} x methods
    .venv/bin/python benchmarks/tracking.py --frames 60 --size 160x128 --methods none icp

Held-out synthetic sequences (``recon.synth.generate``): scenes abdomen and colon, lightings
endoscope and severe, seeds 301-304 (not used for tuning: ICP was tuned on the demo sequence, seed 0,
and the tests' seeds 5 and 21, ``photo`` on seeds 311-314 via ``--sequences``; the demo model was
trained on abdomen seeds 11-16). ``--speed-frames`` adds the 320x256 fast path's cost per method. For each sequence,
depth source (``gt``: the tracker's own check; ``net``: the shipped demo model, median-scaled per
frame to GT, the paper's protocol) and method, one ``recon run`` reports ATE after Sim(3),
the reference's 5-frame snippet ATE, mesh accuracy / completeness (``summary.json``'s
evaluation), frames/s and the tracking stage's time per frame. No full-width model is available
on this machine, so only the demo model (ResNet-18 at width 0.25, 160x128) gives network depth.
Timings on the shared 2-core machine are noisy. JSON to ``benchmarks/results/tracking.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

SEQUENCES = [("abdomen", "endoscope", 301), ("abdomen", "severe", 302), ("colon", "endoscope", 303),
             ("colon", "severe", 304)]


def _machine() -> dict:
    import torch

    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(), "loadavg_at_start": [round(x, 2) for x in os.getloadavg()]}


def _sim3_mesh_metrics(out: Path, sequence: str, data_root: Path) -> dict:
    """A relative-units run's mesh against the GT mesh after the Sim(3) that aligns its camera
    positions to the GT ones (the run's own evaluation skips the mesh without metric units)."""
    import trimesh

    from recon.data import open_sequence
    from recon.evaluation import surface_metrics
    from recon.metrics import umeyama_alignment
    from recon.trajectory import read_trajectory

    seq = open_sequence(sequence, data_root=str(data_root))
    T = read_trajectory(out / "trajectory.txt").T_world_cam
    T[:, :3, 3] /= 1000.0  # a relative-units TUM file holds the units as they are; the reader took them for metres
    s, R, t = umeyama_alignment(T[:, :3, 3], seq.poses()[:, :3, 3])
    mesh = trimesh.load(out / "mesh.ply", process=False)
    r = surface_metrics((s * np.asarray(mesh.vertices) @ R.T + t, mesh.faces), seq.gt_mesh_path, n_samples=20000)
    return {"accuracy": r.accuracy, "completeness": r.completeness}


def _tracking(spec: str):
    """A method spec -> TrackingConfig: "photo", or "photo:motion" for ``--track-init motion``."""
    from pipelines.run_config import TrackingConfig

    method, _, init = spec.partition(":")
    return TrackingConfig(method=method, init=init or "posenet")


def _one(data_root: Path, name: str, size: tuple[int, int], depth: str, method: str, out: Path,
         scale_mode: str = "auto") -> dict:
    from pipelines.reconstruct import RunConfig, reconstruct

    cfg = RunConfig(sequence=f"synthetic/{name}", data_root=str(data_root), out=str(out), depth_source=depth,
                    size=size, progress=False, verbose=False, tracking=_tracking(method))
    cfg.recording.enabled = False
    cfg.scale.mode = scale_mode
    s = reconstruct(cfg).to_dict()
    ev, tr = s["evaluation"], s["tracking"]
    if "mesh" in ev:
        mesh = ev["mesh"]
    else:
        from recon.errors import ReconError

        try:
            mesh = _sim3_mesh_metrics(out, f"synthetic/{name}", data_root)
        except ReconError as e:  # e.g. a collapsed trajectory: the aligned mesh lands nowhere near the GT
            mesh = {"accuracy": None, "completeness": None, "error": str(e).split(":", 1)[-1].strip()}
    return {"ate_sim3_mm": ev["pose"]["ate_sim3"], "ate_snippet_mm": ev["pose"]["ate_snippet"],
            "mesh_accuracy_mm": mesh["accuracy"], "mesh_completeness_mm": mesh["completeness"],
            "mesh_frame": "anchored at frame 0" if "mesh" in ev else "Sim(3) of the trajectory to GT",
            "mesh_error": mesh.get("error"),
            "frames_per_s": s["frames_per_s"], "tracking_ms_per_frame": 1e3 * s["timings_s"].get("tracking", 0.0)
            / s["frames"], "tracked": tr.get("tracked"), "fallbacks": tr.get("fallbacks"),
            "skipped": tr.get("skipped"), "status_counts": tr.get("status_counts")}


def _speed(root: Path, frames: int, methods: list[str], out: Path) -> list[dict]:
    """The fast path of ``benchmarks/reconstruct.py`` at 320x256 (full-width random-init networks,
    DepthNet on every 4th frame, relative scale, no recording, no evaluation) with each tracking
    method: frames/s and the tracking stage's ms per frame (speed does not depend on the weights)."""
    from nets import NetConfig, Networks
    from pipelines.reconstruct import RunConfig, reconstruct
    from recon.checkpoints import save_checkpoint
    from recon.synth import SynthConfig, generate, sequence_is_current

    size = (320, 256)
    name = f"trk_speed_{size[0]}x{size[1]}_{frames}"
    if not sequence_is_current(root / "synthetic" / name, frames):
        generate(SynthConfig(frames=frames, width=size[0], height=size[1], seed=0), root / "synthetic" / name,
                 progress=False, overwrite=True)
    ckpt = save_checkpoint(out / "random.ckpt", Networks(NetConfig(use_af=False, use_of=False)),
                           {"data": {"width": size[0], "height": size[1]}})
    rows = []
    for method in methods:
        cfg = RunConfig(sequence=f"synthetic/{name}", data_root=str(root),
                        out=str(out / f"speed_{method.replace(':', '_')}"), weights=str(ckpt), size=size,
                        progress=False, verbose=False, depth_on_keyframes_only=True, tracking=_tracking(method))
        cfg.recording.enabled = False
        cfg.evaluation.enabled = False
        cfg.scale.mode = "relative"
        cfg.fusion.stride = 4
        s = reconstruct(cfg).to_dict()
        row = {"size": list(size), "frames": s["frames"], "method": method, "frames_per_s": s["frames_per_s"],
               "tracking_ms_per_frame": 1e3 * s["timings_s"].get("tracking", 0.0) / s["frames"],
               "timings_s": s["timings_s"]}
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def markdown_table(results: list[dict]) -> str:
    """The README's table: one row per sequence, ATE after Sim(3) / mesh accuracy (mm) per
    (depth, scale mode, method) column, the best network-depth column of each mode in bold."""
    cols = list(dict.fromkeys((r["depth"], r["scale_mode"], r["method"]) for r in results))
    seqs = list(dict.fromkeys((r["scene"], r["lighting"], r["seed"]) for r in results))
    cell = {((r["scene"], r["lighting"], r["seed"]), (r["depth"], r["scale_mode"], r["method"])): r for r in results}
    name = lambda c: f"{c[0]}{'' if c[1] == 'auto' else ', ' + c[1]}: {c[2]}"  # noqa: E731
    lines = ["| sequence | " + " | ".join(name(c) for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for q in seqs:
        row = []
        for c in cols:
            r = cell.get((q, c))
            if r is None:
                row.append("")
                continue
            acc = r["mesh_accuracy_mm"]
            text = f"{r['ate_sim3_mm']:.2f} / " + ("n/a" if acc is None else f"{acc:.2f}")
            rivals = [cell[(q, d)]["ate_sim3_mm"] for d in cols if d[:2] == c[:2] and (q, d) in cell]
            row.append(f"**{text}**" if c[0] == "net" and r["ate_sim3_mm"] == min(rivals) else text)
        lines.append(f"| {q[0]}, {q[1]} ({q[2]}) | " + " | ".join(row) + " |")
    return "\n".join(lines)


def _combinations(args) -> list[tuple[str, str, str]]:
    """(depth source, scale mode, method) runs per sequence: relative units only with network depth."""
    return [(depth, mode, method) for depth in args.depth
            for mode in (args.scale_modes if depth == "net" else ["auto"]) for method in args.methods]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", default="160x128", help="WxH (the demo model's size)")
    ap.add_argument("--methods", nargs="+", default=["none", "icp", "icp-prior", "photo"],
                    help="tracking methods; photo:motion = photo with --track-init motion")
    ap.add_argument("--depth", nargs="+", default=["gt", "net"], choices=["gt", "net"])
    ap.add_argument("--scale-modes", nargs="+", default=["auto", "relative"], choices=["auto", "relative"],
                    help="network depth: auto (per-frame GT median, the paper's protocol) and/or relative units (no "
                         "GT at use time; the mesh is then evaluated after the Sim(3) of the trajectory)")
    ap.add_argument("--sequences", nargs="+", default=None, metavar="SCENE:LIGHTING:SEED",
                    help="instead of the held-out four, e.g. abdomen:endoscope:311 (for tuning)")
    ap.add_argument("--data-root", default=None, help="where the sequences are generated (default: a temp dir)")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "tracking.json"))
    ap.add_argument("--speed-frames", type=int, default=200,
                    help="frames of the 320x256 fast-path speed run (0 = skip it)")
    ap.add_argument("--speed-only", action="store_true", help="only the 320x256 fast-path speed run")
    ap.add_argument("--table", metavar="JSON", help="print the README's markdown table of a results file and exit")
    ap.add_argument("--speed-methods", nargs="+", default=["none", "photo"])
    args = ap.parse_args()
    if args.table:
        print(markdown_table(json.loads(Path(args.table).read_text())["results"]))
        return 0
    import tempfile

    from recon.synth import SynthConfig, generate, sequence_is_current

    w, h = (int(x) for x in args.size.lower().split("x"))
    tmp = tempfile.TemporaryDirectory()
    root = Path(args.data_root or tmp.name)
    results, t0 = [], time.perf_counter()
    machine = _machine()
    sequences = SEQUENCES if not args.sequences else [(a, b, int(c)) for a, b, c in
                                                       (x.split(":") for x in args.sequences)]
    for scene, lighting, seed in ([] if args.speed_only else sequences):
        name = f"trk_{scene}_{lighting}_{seed}_{args.frames}"
        folder = root / "synthetic" / name
        if not sequence_is_current(folder, args.frames):
            generate(SynthConfig(scene=scene, lighting=lighting, frames=args.frames, width=w, height=h, seed=seed),
                     folder, progress=False, overwrite=True)
        for depth, mode, method in _combinations(args):
            tag = f"{name}_{depth}_{mode}_{method}"
            r = _one(root, name, (w, h), depth, method, Path(tmp.name) / "out" / tag, mode)
            row = {"scene": scene, "lighting": lighting, "seed": seed, "depth": depth, "scale_mode": mode,
                   "method": method, **r}
            print(json.dumps(row), flush=True)
            results.append(row)
    speed = _speed(root, args.speed_frames, args.speed_methods, Path(tmp.name)) if args.speed_frames else []
    argv = ["DIR" if i and sys.argv[i] == args.data_root else a for i, a in enumerate(sys.argv)][1:]
    doc = {"command": "python benchmarks/tracking.py " + " ".join(argv), "machine": machine,
           "frames": args.frames, "size": [w, h], "weights": "recon/assets/demo.ckpt (no full-width model "
           "available)", "scale": "auto = per-frame median ratio to GT depth; relative = one factor (median depth of frame 0 = 1)", "wall_s": time.perf_counter() - t0,
           "note": "timings on a shared 2-core CPU: noisy", "results": results,
           "fast_path_320x256": speed}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

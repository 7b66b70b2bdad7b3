"""Inference throughput: DepthNet frames/s and PoseNet pairs/s, fp32 vs the fast path vs the
compiled fast path.

    .venv/bin/python benchmarks/inference.py --out benchmarks/results/inference.json [--weights W]

Full-width ResNet-18 networks at 320x256, batch 1 and 8, medians of --repeats timed runs after
a warm-up; "fp32" is the networks as they are (the reference implementation's arithmetic),
"fast" is ``recon.inference.Predictor``'s auto precision for the device, "compiled" the same with
``compile=True`` (torch.compile, inductor with weight freezing; its first full batch per network
and batch size is timed separately as "compile_s", with inductor's on-disk cache in a fresh
temporary folder unless --warm-cache, so the figure is what a first run on a machine pays).
Each timed round runs fp32, fast and compiled in turn (the machine is shared: compare within a
run). Also reports the Abs Rel of fast-path and compiled depth against fp32 depth. Without --weights the networks have random weights, with
the depth head's bias set so the disparity is small (~0.001, depth ~60), as trained endoscopy
models produce, so bf16 rounding is not hidden by a disparity near 0.5.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nets import NetConfig, Networks  # noqa: E402
from recon.checkpoints import load_networks  # noqa: E402
from recon.inference import Predictor, cpu_has_bf16  # noqa: E402
from recon.io import write_json_atomic  # noqa: E402

REFERENCE_FP32_BATCH1 = {"depth_frames_per_s": 13.0, "pose_pairs_per_s": 12.0}  # issue 3, this machine


def _time(fn, repeats: int) -> float:
    fn()  # warm-up (oneDNN primitive creation)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _time_interleaved(fns: dict, repeats: int) -> dict:
    """Median seconds per call of each function, the functions called in turn in every round."""
    for fn in fns.values():
        fn()  # warm-up
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def _once(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def machine() -> dict:
    cpu = ""
    try:
        cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                    if ln.startswith("model name")), "")
    except OSError:
        pass
    return {"platform": platform.platform(), "cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu_bf16": cpu_has_bf16(), "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "torch": torch.__version__, "threads": torch.get_num_threads(), "python": platform.python_version(),
            "load_average_1_5_15min": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/results/inference.json", help="JSON result file")
    ap.add_argument("--weights", default=None, help="weights folder or checkpoint (default: random weights)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median reported)")
    ap.add_argument("--batches", default="1,8", help="batch sizes")
    ap.add_argument("--no-compile", action="store_true", help="skip the compiled path")
    ap.add_argument("--warm-cache", action="store_true",
                    help="use inductor's usual on-disk cache (compile_s then reflects earlier runs)")
    args = ap.parse_args(argv)
    if not args.no_compile and not args.warm_cache:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="inductor_bench_")

    start_machine = machine()
    torch.manual_seed(0)
    if args.weights:
        nets, _ = load_networks(args.weights)
    else:
        nets = Networks(NetConfig(use_af=False, use_of=False)).eval()
        with torch.no_grad():
            nets.depth.decoder.heads[0].bias.fill_(-6.9)  # sigmoid(-6.9) ~ 0.001
    W, H = 320, 256
    batches = [int(b) for b in args.batches.split(",")]
    images = torch.rand(max(batches), 3, H, W)
    other = torch.rand(max(batches), 3, H, W)
    predictors = {"fp32": Predictor(nets, args.device, "fp32"), "fast": Predictor(nets, args.device, "auto")}
    if not args.no_compile:
        predictors["compiled"] = Predictor(nets, args.device, "auto", compile=True)

    results = []
    for b in batches:
        row = {"batch": b}
        x, y = images[:b], other[:b]
        for p in predictors.values():
            p.batch_size = b
        if "compiled" in predictors:
            pc = predictors["compiled"]
            row["compiled_depth_compile_s"] = round(_once(lambda: pc.disparity(x)), 1)
            row["compiled_pose_compile_s"] = round(_once(lambda: pc.relative_poses(x, y)), 1)
            print("compiled", row, "error:", pc.compile_error, flush=True)
        depth_s = _time_interleaved({n: (lambda p=p: p.disparity(x)) for n, p in predictors.items()}, args.repeats)
        pose_s = _time_interleaved({n: (lambda p=p: p.relative_poses(x, y)) for n, p in predictors.items()},
                                   args.repeats)
        for n in predictors:
            row[f"{n}_depth_frames_per_s"] = round(b / depth_s[n], 2)
            row[f"{n}_pose_pairs_per_s"] = round(b / pose_s[n], 2)
        for n in [k for k in predictors if k != "fp32"]:
            prefix = "speedup" if n == "fast" else f"{n}_speedup"
            row[f"{prefix}_depth"] = round(row[f"{n}_depth_frames_per_s"] / row["fp32_depth_frames_per_s"], 2)
            row[f"{prefix}_pose"] = round(row[f"{n}_pose_pairs_per_s"] / row["fp32_pose_pairs_per_s"], 2)
        if "compiled" in predictors:
            row["compiled_vs_fast_depth"] = round(row["compiled_depth_frames_per_s"] / row["fast_depth_frames_per_s"], 2)
            row["compiled_vs_fast_pose"] = round(row["compiled_pose_pairs_per_s"] / row["fast_pose_pairs_per_s"], 2)
        print(row, flush=True)
        results.append(row)

    d32 = predictors["fp32"].depth(images)
    dfast = predictors["fast"].depth(images)
    abs_rel = float(((dfast - d32).abs() / d32).mean())
    extra = {}
    if "compiled" in predictors:
        pc = predictors["compiled"]
        pc.batch_size = images.shape[0]  # a full batch: the compiled graph
        dcomp = pc.depth(images)
        extra = {"compiled_vs_fp32_depth_abs_rel": float(((dcomp - d32).abs() / d32).mean()),
                 "compiled_vs_fast_depth_abs_rel": float(((dcomp - dfast).abs() / dfast).mean()),
                 "compile_error": pc.compile_error,
                 "inductor_cache": "warm (default folder)" if args.warm_cache else "fresh temporary folder"}
    best = {k: max(r[f"fast_{k}"] for r in results) for k in REFERENCE_FP32_BATCH1}
    report = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine_at_start": start_machine,
        "machine": machine(),
        "size": [W, H],
        "network": "ResNet-18, width 1.0" + (f", weights {args.weights}" if args.weights else ", random weights"),
        "fast_precision": predictors["fast"].precision,
        "device": str(predictors["fast"].device),
        "repeats": args.repeats,
        "results": results,
        "fast_vs_fp32_depth_abs_rel": abs_rel,
        **extra,
        "reference_fp32_batch1": REFERENCE_FP32_BATCH1,
        "best_fast_vs_reference": {k: round(best[k] / REFERENCE_FP32_BATCH1[k], 2) for k in best},
        **({"best_compiled_vs_reference": {k: round(max(r[f"compiled_{k}"] for r in results) / v, 2)
                                           for k, v in REFERENCE_FP32_BATCH1.items()}} if "compiled" in predictors else {}),
        "note": "shared 2-core machine: compare numbers within one run (fp32, fast and compiled measured "
                "interleaved, round by round)",
    }
    write_json_atomic(args.out, report)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Inference throughput: DepthNet frames/s and PoseNet pairs/s, fp32 vs the fast path.

    .venv/bin/python benchmarks/inference.py --out benchmarks/results/inference.json [--weights W]

Full-width ResNet-18 networks at 320x256, batch 1 and 8, medians of --repeats timed runs after
a warm-up; "fp32" is the networks as they are (the reference implementation's arithmetic),
"fast" is ``recon.inference.Predictor``'s auto precision for the device. Also reports the Abs Rel
of fast-path depth against fp32 depth. Without --weights the networks have random weights, with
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
    args = ap.parse_args(argv)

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

    results = []
    for b in batches:
        row = {"batch": b}
        for name, p in predictors.items():
            p.batch_size = b
            x, y = images[:b], other[:b]
            row[f"{name}_depth_frames_per_s"] = round(b / _time(lambda: p.disparity(x), args.repeats), 2)
            row[f"{name}_pose_pairs_per_s"] = round(b / _time(lambda: p.relative_poses(x, y), args.repeats), 2)
            print(name, row, flush=True)
        row["speedup_depth"] = round(row["fast_depth_frames_per_s"] / row["fp32_depth_frames_per_s"], 2)
        row["speedup_pose"] = round(row["fast_pose_pairs_per_s"] / row["fp32_pose_pairs_per_s"], 2)
        results.append(row)

    d32 = predictors["fp32"].depth(images)
    dfast = predictors["fast"].depth(images)
    abs_rel = float(((dfast - d32).abs() / d32).mean())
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
        "reference_fp32_batch1": REFERENCE_FP32_BATCH1,
        "best_fast_vs_reference": {k: round(best[k] / REFERENCE_FP32_BATCH1[k], 2) for k in best},
        "note": "shared 2-core machine: compare numbers within one run (fp32 and fast measured interleaved)",
    }
    write_json_atomic(args.out, report)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

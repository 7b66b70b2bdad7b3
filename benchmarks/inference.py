"""Inference throughput: DepthNet frames/s and PoseNet pairs/s, fp32 vs the fast path vs the
compiled fast path.

    .venv/bin/python benchmarks/inference.py --out benchmarks/results/inference.json [--weights W]

Full-width ResNet-18 networks at 320x256, batch 1 and 8, medians of --repeats timed runs after
a warm-up; "reference" is the networks as they are, eager fp32, one frame at a time (the
reference implementation's loop: ``Reference``, the baseline of every ``*_vs_reference`` ratio,
measured in the same rounds), "fp32" is ``recon.inference.Predictor``'s fp32 path (the inference
copy: BatchNorm folded, channels_last), "fast" is ``recon.inference.Predictor``'s auto precision for the device, "compiled" the same with
``compile=True`` (torch.compile, inductor with weight freezing; its first full batch per network
and batch size is timed separately as "compile_s", with inductor's on-disk cache in a fresh
temporary folder unless --warm-cache, so the figure is what a first run on a machine pays).
Each timed round runs reference, fp32, fast and compiled in turn (the machine is shared: compare within a
run). Also reports the Abs Rel of fast-path and compiled depth against fp32 depth. Without --weights the networks have random weights, with
the depth head's bias set so the disparity is small (~0.001, depth ~60), as trained endoscopy
models produce, so bf16 rounding is not hidden by a disparity near 0.5.

    .venv/bin/python benchmarks/inference.py --engines --out benchmarks/results/<cpu class>/engines.json

``--engines``: the inference engines side by side (``recon.engines``, through the same
``Predictor(engine=...)`` a run uses) at --sizes (default 160x128 with the shipped demo model and
320x256 with a random full-width ResNet-18), batch 1 and 8: PyTorch fp32 and its fast path (bf16
where native), ONNX Runtime fp32, OpenVINO fp32 (and bf16 where native), OpenVINO int8 (NNCF
post-training quantisation) calibrated on synthetic frames (``recon synth``, seed 0) and, where
../shared/realdata/sinus_dev exists, on real frames. Each engine's depth error against fp32 is
measured on held-out frames (synthetic seed 1; the real frames not used for calibration): Abs
Rel of depth and the max |disparity - fp32 disparity|; PoseNet's relative error of its pose
vectors. Engines whose packages are missing are left out (listed under "missing").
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
from recon import engines as E  # noqa: E402
from recon.checkpoints import DEMO_WEIGHTS  # noqa: E402
from recon.io import write_json_atomic  # noqa: E402



class Reference:
    """The baseline of every ratio, measured in the same run: the networks as they are (unfolded
    BatchNorm, every decoder head), fp32, eager, one frame (pair) at a time: the reference
    implementation's inference loop. ``batch_size`` is accepted and ignored."""

    def __init__(self, nets):
        self.nets, self.batch_size = nets, 1

    @torch.inference_mode()
    def disparity(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.nets.depth(x[i:i + 1]).disp[0] for i in range(len(x))])

    @torch.inference_mode()
    def pose_vectors(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = [self.nets.pose(x[i:i + 1], y[i:i + 1]) for i in range(len(x))]
        return torch.cat([o.axis_angle for o in out]), torch.cat([o.translation for o in out])

    def relative_poses(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        from recon.geometry import pose_vec_to_matrix

        return pose_vec_to_matrix(*self.pose_vectors(x, y))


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
    ap.add_argument("--engines", action="store_true", help="compare the inference engines (see above)")
    ap.add_argument("--sizes", default="160x128,320x256", help="--engines: WxH sizes (160x128: the demo model)")
    ap.add_argument("--real", default=str(Path(__file__).resolve().parents[2] / "shared" / "realdata" / "sinus_dev"),
                    help="--engines: folder of real frames (calibration and held-out); skipped when absent")
    args = ap.parse_args(argv)
    if args.engines:
        return engines_main(args)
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
    predictors = {"reference": Reference(nets), "fp32": Predictor(nets, args.device, "fp32"),
                  "fast": Predictor(nets, args.device, "auto")}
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
        for n in [k for k in predictors if k not in ("fp32", "reference")]:
            prefix = "speedup" if n == "fast" else f"{n}_speedup"
            row[f"{prefix}_depth"] = round(row[f"{n}_depth_frames_per_s"] / row["fp32_depth_frames_per_s"], 2)
            row[f"{prefix}_pose"] = round(row[f"{n}_pose_pairs_per_s"] / row["fp32_pose_pairs_per_s"], 2)
        for n in [k for k in predictors if k != "reference"]:
            row[f"{n}_vs_reference_depth"] = round(depth_s["reference"] / depth_s[n], 2)
            row[f"{n}_vs_reference_pose"] = round(pose_s["reference"] / pose_s[n], 2)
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
    kinds = {"depth": "depth_frames_per_s", "pose": "pose_pairs_per_s"}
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
        "reference": Reference.__doc__.split(":")[0].strip() + " (measured in the same rounds)",
        **{f"best_{n}_vs_reference": {k: max(r[f"{n}_vs_reference_{k}"] for r in results) for k in kinds}
           for n in predictors if n != "reference"},
        "note": "shared 2-core machine: compare numbers within one run (reference, fp32, fast and compiled "
                "measured interleaved, round by round)",
    }
    write_json_atomic(args.out, report)
    print(json.dumps(report, indent=2))
    return 0


# --------------------------------------------------------------------------- --engines
CALIBRATION_FRAMES = 16


def synthetic_frames(size: tuple[int, int], seed: int, n: int) -> torch.Tensor:
    """(n, 3, H, W) RGB [0, 1] frames of ``recon synth`` (abdomen, endoscope lighting) at ``size``."""
    import cv2

    from recon.synth import SynthConfig, generate

    with tempfile.TemporaryDirectory() as tmp:
        out = generate(SynthConfig(frames=n, width=size[0], height=size[1], seed=seed), Path(tmp) / "seq",
                       progress=False)
        files = sorted(out.rglob("image_02/data/*.png"))[:n]
        return torch.stack([torch.from_numpy(cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)).permute(2, 0, 1)
                            for f in files]).float() / 255


def real_frames(folder: Path, size: tuple[int, int]) -> torch.Tensor | None:
    """(n, 3, H, W) frames of a folder of JPEGs, centre-cropped to the aspect of ``size`` and resized."""
    import cv2

    files = sorted(folder.glob("*.jpg"))
    if not files:
        return None
    out = []
    for f in files:
        img = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
        h, w = img.shape[:2]
        cw = min(w, round(h * size[0] / size[1]))
        ch = min(h, round(cw * size[1] / size[0]))
        x0, y0 = (w - cw) // 2, (h - ch) // 2
        img = cv2.resize(img[y0:y0 + ch, x0:x0 + cw], size, interpolation=cv2.INTER_AREA)
        out.append(torch.from_numpy(img).permute(2, 0, 1))
    return torch.stack(out).float() / 255


def _depth_errors(disp: torch.Tensor, disp32: torch.Tensor) -> dict:
    d, d32 = (geometry_depth(x) for x in (disp, disp32))
    return {"abs_rel": round(float(((d - d32).abs() / d32).mean()), 6),
            "max_disp_err": float((disp - disp32).abs().max())}


def geometry_depth(disp: torch.Tensor) -> torch.Tensor:
    from recon.geometry import disp_to_depth

    return disp_to_depth(disp)[1]


def engines_main(args) -> int:
    os.environ.setdefault("RECON_CACHE", tempfile.mkdtemp(prefix="recon_engines_bench_"))
    start_machine = machine()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    batches = [int(b) for b in args.batches.split(",")]
    real_folder = Path(args.real)
    missing = [v for v in E.VARIANTS if not E.available(v)]
    rows, errors, setup = [], {}, {}
    for size in sizes:
        torch.manual_seed(0)
        W, H = size
        if args.weights or size == (160, 128):
            label = args.weights or "demo"
            nets, _ = load_networks(args.weights or DEMO_WEIGHTS)
        else:
            label = "random full-width ResNet-18 (depth head bias -6.9)"
            nets = Networks(NetConfig(use_af=False, use_of=False)).eval()
            with torch.no_grad():
                nets.depth.decoder.heads[0].bias.fill_(-6.9)
        synth_calib = synthetic_frames(size, 0, CALIBRATION_FRAMES)
        held_synth = synthetic_frames(size, 1, CALIBRATION_FRAMES)
        real = real_frames(real_folder, size) if real_folder.is_dir() else None
        variants = {"fp32": ("torch", "fp32", None), "fast": ("torch", "auto", None)}
        if E.available("onnxruntime"):
            variants["onnxruntime"] = ("onnxruntime", "fp32", None)
        if E.available("openvino"):
            variants["openvino"] = ("openvino", "fp32", None)
            if cpu_has_bf16():
                variants["openvino_bf16"] = ("openvino", "bf16", None)
        if E.available("openvino-int8"):
            variants["openvino_int8_synth"] = ("openvino-int8", "fp32", synth_calib)
            if real is not None:
                variants["openvino_int8_real"] = ("openvino-int8", "fp32", real[:CALIBRATION_FRAMES])
        predictors = {"reference": Reference(nets)}
        for n, (engine, precision, calib) in variants.items():
            if calib is not None:  # a fresh int8 model per calibration set
                os.environ["RECON_CACHE"] = tempfile.mkdtemp(prefix=f"recon_engines_{n}_")
            p = Predictor(nets, "cpu", precision, engine=engine, calibration=calib)
            t = time.perf_counter()
            p.disparity(held_synth[:1])
            p.relative_poses(held_synth[1:2], held_synth[:1])
            setup[f"{W}x{H}_{n}_first_call_s"] = round(time.perf_counter() - t, 2)  # export / quantise / compile
            predictors[n] = p
        # accuracy on held-out frames
        held = {"synthetic": held_synth, **({"real": real[CALIBRATION_FRAMES:]} if real is not None else {})}
        for kind, frames in held.items():
            with torch.inference_mode():  # against the networks as they are, fp32
                ref = predictors["reference"]
                d32, p32 = ref.disparity(frames), ref.pose_vectors(frames[1:], frames[:-1])
                for n, p in predictors.items():
                    if n == "reference":
                        continue
                    e = _depth_errors(p.disparity(frames), d32)
                    e["pose_rel_err"] = round(E.output_error("pose", p._run("pose", frames[1:], frames[:-1]), p32), 6)
                    errors[f"{W}x{H}_{kind}_{n}"] = e
        for b in batches:
            x, y = held_synth[:b], held_synth[b:2 * b] if 2 * b <= len(held_synth) else held_synth[:b].flip(0)
            for p in predictors.values():
                p.batch_size = b
            depth_s = _time_interleaved({n: (lambda p=p: p.disparity(x)) for n, p in predictors.items()}, args.repeats)
            pose_s = _time_interleaved({n: (lambda p=p: p.relative_poses(x, y)) for n, p in predictors.items()},
                                       args.repeats)
            row = {"size": f"{W}x{H}", "weights": label, "batch": b}
            for n in predictors:
                row[f"{n}_depth_frames_per_s"] = round(b / depth_s[n], 2)
                row[f"{n}_pose_pairs_per_s"] = round(b / pose_s[n], 2)
            for n in predictors:
                if n not in ("fp32", "reference"):
                    row[f"{n}_vs_fp32_depth"] = round(depth_s["fp32"] / depth_s[n], 2)
                    row[f"{n}_vs_fp32_pose"] = round(pose_s["fp32"] / pose_s[n], 2)
                if n != "reference":
                    row[f"{n}_vs_reference_depth"] = round(depth_s["reference"] / depth_s[n], 2)
                    row[f"{n}_vs_reference_pose"] = round(pose_s["reference"] / pose_s[n], 2)
            print(row, flush=True)
            rows.append(row)
        for n, p in ((n, p) for n, p in predictors.items() if n != "reference"):
            fallbacks = [d.to_dict() for d in p.engine_decisions.values() if d.variant != variants[n][0]]
            if fallbacks:
                setup[f"{W}x{H}_{n}_fell_back"] = fallbacks
    report = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine_at_start": start_machine, "machine": machine(), "cpu_model": E.cpu_model(),
        "engines": {p: E._version(p) for p in ("onnx", "onnxruntime", "openvino", "nncf")}, "missing": missing,
        "repeats": args.repeats, "calibration_frames": CALIBRATION_FRAMES,
        "held_out": "synthetic: recon synth seed 1 (calibration: seed 0), 16 frames; real: sinus_dev frames 17-35 "
                    "(calibration: frames 1-16), centre-cropped and resized",
        "results": rows, "errors_vs_fp32": errors, "setup": setup,
        "reference": Reference.__doc__.split(":")[0].strip() + " (measured in the same rounds)",
        "note": "shared 2-core machine: compare within one run (engines interleaved round by round); ratios "
                "to fp32 and to the reference measured in the same rounds; errors against the reference",
    }
    write_json_atomic(args.out, report)
    print(json.dumps({k: report[k] for k in ("errors_vs_fp32", "setup")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where DepthNet's (and PoseNet's) time goes, layer by layer, against this CPU's roofline.

    .venv/bin/python benchmarks/layer_profile.py --out benchmarks/results/<cpu class>/layers.json
    ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 .venv/bin/python benchmarks/layer_profile.py ...
        # PyTorch confined to AVX2 (no AVX-512, no bf16): what an AVX2-only CPU runs, on a newer one

Full-width ResNet-18 networks (random weights: speed does not depend on them) at --size, batch
--batch, --threads torch threads, in the precision PyTorch runs them in ``recon run``'s
``--precision fp32`` (the networks as they are, the reference's arithmetic) and in the inference
copy (``recon.inference._fast_copy``: BatchNorm folded, channels_last, only the scale-0 head; fp32,
and bf16 where the CPU has it natively). Each leaf module is timed by forward hooks (CPU work is
synchronous), the fastest of --repeats passes after a warm-up (the minimum, not the median: on a
shared VM the other tenants only ever add time); its arithmetic (multiply-adds of
convolutions and linear layers) gives its GFLOP/s. The peaks are measured in the same run with the
same threads and ISA: arithmetic per precision, the best of a large matrix product (``torch.mm``,
2048^3) and of the fastest layer of any variant in that precision (oneDNN's convolutions beat
``torch.mm`` here; the ISA's nominal peak needs the clock, which a VM does not state), and memory
bandwidth (a 256 MiB copy). A layer's "roofline_ms" is max(its FLOPs / that peak, its bytes read
and written / the bandwidth): the time it would take at the rate this machine demonstrably
reaches; "x_roofline" how far above that it runs. A network's roofline is the sum over layers.

Writes JSON with the command, the machine (CPU model, flags, torch's CPU capability), the peaks
and per network and variant: total ms, the roofline total, and the layers sorted by time.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nets import NetConfig, Networks  # noqa: E402
from recon.allocator import tune_for_large_tensors  # noqa: E402
from recon.inference import _fast_copy, _Outputs, cpu_has_bf16  # noqa: E402
from recon.io import write_json_atomic  # noqa: E402


def machine() -> dict:
    flags = ""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        pass
    model = next((line.split(":", 1)[1].strip() for line in flags.splitlines() if line.startswith("model name")), platform.processor())
    isa = sorted({f for f in flags.split() if f.startswith(("avx512", "amx")) or f in ("avx2", "fma")})
    return {"cpu": model, "flags": isa, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA"), "aten_cpu_capability": os.environ.get("ATEN_CPU_CAPABILITY"),
            "cpu_bf16_usable": cpu_has_bf16(), "threads": torch.get_num_threads(), "torch": torch.__version__,
            "python": platform.python_version(), "load_average_1_5_15min": [round(x, 2) for x in os.getloadavg()]}


def matmul_peak(dtype=torch.float32, n: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of an n^3 matrix product (the fastest of ``repeats``)."""
    a, b = torch.rand(n, n, dtype=dtype), torch.rand(n, n, dtype=dtype)
    torch.mm(a, b)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        ts.append(time.perf_counter() - t)
    return 2 * n ** 3 / min(ts) / 1e9


def bandwidth(mib: int = 256, repeats: int = 5) -> float:
    """GB/s of a large copy (bytes read + written; the fastest of ``repeats``)."""
    a = torch.empty(mib << 18, dtype=torch.float32).fill_(1.0)
    b = torch.empty_like(a)
    b.copy_(a)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        b.copy_(a)
        ts.append(time.perf_counter() - t)
    return 2 * a.numel() * 4 / min(ts) / 1e9


def _macs(mod: nn.Module, out: torch.Tensor) -> int:
    if isinstance(mod, nn.Conv2d):
        k = mod.kernel_size[0] * mod.kernel_size[1] * mod.in_channels // mod.groups
        return out.numel() * k
    if isinstance(mod, nn.Linear):
        return out.numel() * mod.in_features
    return 0


def profile(module: nn.Module, call, repeats: int) -> dict[str, dict]:
    """Per leaf module: its fastest ms over ``repeats`` passes, GMAC, bytes in + out, output shape."""
    leaves = {n: m for n, m in module.named_modules() if not list(m.children()) and n}
    times: dict[str, list[float]] = {n: [] for n in leaves}
    info: dict[str, dict] = {}
    started: dict[str, float] = {}
    hooks = []
    for name, mod in leaves.items():
        def pre(m, inp, name=name):
            started[name] = time.perf_counter()

        def post(m, inp, out, name=name):
            dt = time.perf_counter() - started[name]
            times[name].append(dt)
            o = out if isinstance(out, torch.Tensor) else None
            if o is not None and name not in info:
                i = inp[0] if inp and isinstance(inp[0], torch.Tensor) else None
                info[name] = {"type": type(m).__name__, "out_shape": list(o.shape), "gmac": _macs(m, o) / 1e9,
                              "bytes": o.numel() * o.element_size() + (i.numel() * i.element_size() if i is not None else 0)
                              + sum(p.numel() * p.element_size() for p in m.parameters())}
        hooks += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]
    try:
        with torch.inference_mode():
            call()  # warm-up (oneDNN primitive creation, weight reorders)
            for t in times.values():
                t.clear()
            for _ in range(repeats):
                call()
    finally:
        for h in hooks:
            h.remove()
    calls = {n: len(t) // repeats for n, t in times.items()}  # a module called k times a pass: k per pass
    return {n: {**info.get(n, {"type": type(leaves[n]).__name__}),
                "ms": 1e3 * min(sum(t[r * calls[n]:(r + 1) * calls[n]]) for r in range(repeats)), "calls": calls[n]}
            for n, t in times.items() if t}


def timed(call, repeats: int) -> float:
    with torch.inference_mode():
        call()
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            call()
            ts.append(time.perf_counter() - t)
    return 1e3 * min(ts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="320x256", help="WxH")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--top", type=int, default=25, help="layers listed per network and variant")
    ap.add_argument("--out", default="benchmarks/results/layers.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    tune_for_large_tensors()  # as recon's Predictor does on CPU (RECON_MALLOC=default: not)
    W, H = (int(v) for v in args.size.lower().split("x"))
    torch.manual_seed(0)
    nets = Networks(NetConfig(use_af=False, use_of=False)).eval()
    x = torch.rand(args.batch, 3, H, W)
    peak, bw = matmul_peak(), bandwidth()
    print(f"peaks: fp32 matmul {peak:.0f} GFLOP/s, copy {bw:.1f} GB/s", flush=True)
    result = {"command": " ".join([Path(sys.executable).name, *sys.argv]), "machine": machine(),
              "size": [W, H], "batch": args.batch, "network": "ResNet-18, width 1.0, random weights",
              "peaks": {"fp32_matmul_gflops": round(peak, 1), "copy_gbytes_per_s": round(bw, 2)}, "networks": {}}
    variants = {"reference fp32": lambda m: m}
    variants["inference copy fp32"] = lambda m: _fast_copy(m, torch.float32, torch.device("cpu"))
    if cpu_has_bf16():
        variants["inference copy bf16"] = lambda m: _fast_copy(m, torch.bfloat16, torch.device("cpu"))
    profiled: dict[tuple[str, str], tuple[float, dict]] = {}
    for name in ("depth", "pose"):
        for label, make in variants.items():
            mod = make(getattr(nets, name))
            dtype = None if label == "reference fp32" else (torch.bfloat16 if "bf16" in label else torch.float32)
            outputs = _Outputs(name, mod, dtype)
            call = (lambda: outputs(x)) if name == "depth" else (lambda: outputs(x, x))
            profiled[name, label] = (timed(call, args.repeats), profile(mod, call, args.repeats))
    # the arithmetic peak per precision: the matmul, or the fastest layer of that precision if faster
    peaks = {"fp32": peak, "bf16": 0.0}
    for (name, label), (_, layers) in profiled.items():
        p = "bf16" if "bf16" in label else "fp32"
        for v in layers.values():
            if v.get("gmac"):
                peaks[p] = max(peaks[p], 2 * v["gmac"] / (v["ms"] / 1e3))
    result["peaks"].update({f"{p}_best_gflops": round(v, 1) for p, v in peaks.items() if v})
    print(f"arithmetic peaks reached: {', '.join(f'{p} {v:.0f} GFLOP/s' for p, v in peaks.items() if v)}", flush=True)
    for (name, label), (total, layers) in profiled.items():
        top_rate = peaks["bf16" if "bf16" in label else "fp32"]
        for v in layers.values():
            flops_ms = 2e3 * v.get("gmac", 0) / top_rate
            bytes_ms = 1e3 * v.get("bytes", 0) / (bw * 1e9)
            v["roofline_ms"] = round(max(flops_ms, bytes_ms), 4)
            v["bound"] = "compute" if flops_ms >= bytes_ms else "memory"
            v["x_roofline"] = round(v["ms"] / v["roofline_ms"], 2) if v["roofline_ms"] > 0 else None
            v["gflops"] = round(2 * v.get("gmac", 0) / (v["ms"] / 1e3), 1) if v.get("gmac") else None
            v["ms"] = round(v["ms"], 4)
        by_type: dict[str, float] = {}
        for v in layers.values():
            by_type[v["type"]] = by_type.get(v["type"], 0.0) + v["ms"]
        gmac = sum(v.get("gmac", 0) for v in layers.values())
        roof = sum(v["roofline_ms"] for v in layers.values())
        hooked = sum(v["ms"] for v in layers.values())
        conv_ms = sum(v["ms"] for v in layers.values() if v.get("gmac"))
        top = sorted(layers.items(), key=lambda kv: -kv[1]["ms"])[:args.top]
        entry = {"total_ms": round(total, 2), "frames_per_s": round(args.batch * 1e3 / total, 2),
                 "gmac_per_frame": round(gmac / args.batch, 3), "roofline_ms": round(roof, 2),
                 "roofline_frames_per_s": round(args.batch * 1e3 / roof, 2) if roof else None,
                 "x_roofline": round(total / roof, 2) if roof else None,
                 "conv_gflops": round(2 * gmac / (conv_ms / 1e3), 1) if conv_ms else None,
                 "in_layers_ms": round(hooked, 2), "outside_layers_ms": round(total - hooked, 2),
                 "ms_by_type": {k: round(v, 2) for k, v in sorted(by_type.items(), key=lambda kv: -kv[1])},
                 "layers": [{"name": n, **v} for n, v in top]}
        result["networks"].setdefault(name, {})[label] = entry
        print(f"{name:5s} {label:20s} {entry['frames_per_s']:6.2f} f/s ({total:.0f} ms a batch; roofline "
              f"{entry['roofline_frames_per_s']} f/s, {entry['x_roofline']}x; convolutions at {entry['conv_gflops']} "
              f"GFLOP/s; {gmac / args.batch:.2f} GMAC a frame); by type {entry['ms_by_type']}", flush=True)
    result["machine_at_end"] = {"load_average_1_5_15min": [round(v, 2) for v in os.getloadavg()]}
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

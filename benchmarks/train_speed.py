"""Stage-2 training speed and peak memory on CPU: fp32 vs the fast path (bf16 autocast +
channels_last + the compiled photometric loss, ``device.compile_losses``), the fast path
without the compiled loss (``fast_eager``) to show what each part buys, and the fast path with
the networks compiled too (``compiled``: ``device.compile_networks``; its one-off compile time,
the warm-up steps', is reported as ``compile_s``).

    .venv/bin/python benchmarks/train_speed.py [--steps 3] [--warmup 1] [--batch 4] [--size 320x256]

``adapt``: the use-time adaptation's step (``recon run --adapt``; see ``adapt_step``), steps/s
beside the reference-arithmetic stage-2 step (``fp32``) of the same run.

Full-width ResNet-18 networks (DepthNet, PoseNet, AFNet trained; OFNet frozen, run without
gradients), the af_stagewise stage-2 objective, random images (speed does not depend on the
content). Each variant runs in its own subprocess so its peak RSS is its own. Writes
``benchmarks/results/train_speed.json`` with the command, machine info, per-step times, median
samples/s, peak RSS, and the reference implementation's figure from the issue (8.2 s per batch-4
stage-2 step here = 0.49 samples/s) for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REFERENCE_SAMPLES_PER_S = 0.49  # the reference's stage-two step on this machine (issue 5)
VARIANTS = ("fp32", "fast_eager", "fast", "compiled", "adapt")


def adapt_step(steps: int, warmup: int, width: int, height: int) -> tuple[list[float], list[float], float, int]:
    """The use-time adaptation's optimiser step (``pipelines.adapt``: its one stage plan, DepthNet +
    PoseNet trained with the full objective, OFNet and AFNet frozen, fp32 eager, batch
    ``AdaptConfig.batch_size``): the shipped demo model at 160x128, a random full-width ResNet-18
    set of networks (the paper's objective) at other sizes. Returns (step times, warm-up times, last
    loss, batch)."""
    import torch

    from nets import NetConfig, Networks
    from pipelines.adapt import _objective_settings, _stage_plan
    from pipelines.adapt_config import AdaptConfig
    from pipelines.objective import TrainModel
    from pipelines.train import make_optimizers, train_step
    from recon.checkpoints import load_weights
    from recon.geometry import intrinsics_pyramid
    from recon.training.batch import Batch

    cfg = AdaptConfig()
    if (width, height) == (160, 128):
        weights = load_weights("demo")
    else:
        torch.manual_seed(0)
        weights = type("FullWidth", (), {"networks": Networks(NetConfig()), "train_config": None,
                                         "has_flow_nets": True})()
    method, loss_weights = _objective_settings(weights)
    networks = weights.networks
    plan = _stage_plan(method, loss_weights, cfg, warmup + steps)
    optimizers, _ = make_optimizers(plan, networks)
    step = plan.steps[0]
    model = TrainModel(networks, plan.method, loss_weights)
    scaler = torch.amp.GradScaler("cpu", enabled=False)
    batch = cfg.batch_size
    g = torch.Generator().manual_seed(0)
    imgs = {o: torch.rand(batch, 3, height, width, generator=g) for o in (0, -1, 1)}
    K = torch.tensor([[0.82 * width, 0, 0.5 * width], [0, 1.02 * height, 0.5 * height], [0, 0, 1.0]])
    Ks = torch.stack(intrinsics_pyramid(K, 4))[None].repeat(batch, 1, 1, 1)
    b = Batch(images=imgs, images_aug=imgs, K=Ks)
    times, warm, loss = [], [], float("nan")
    for i in range(warmup + steps):
        t = time.perf_counter()
        loss = train_step(model, b, step, optimizers[step.key], scaler, plan.optim.grad_clip).value
        (times if i >= warmup else warm).append(time.perf_counter() - t)
    return times, warm, loss, batch


def one(variant: str, steps: int, warmup: int, batch: int, width: int, height: int, threads: int | None) -> dict:
    import torch

    from nets import Networks
    from pipelines.objective import CompiledNetworks, TrainModel
    from pipelines.train import _set_trainable
    from pipelines.train_config import load_train_config
    from recon.training.batch import Batch
    from recon.geometry import intrinsics_pyramid

    if threads:
        torch.set_num_threads(threads)
    if variant == "adapt":
        times, warm, loss, batch = adapt_step(steps, warmup, width, height)
        med = statistics.median(times)
        return {"variant": variant, "step_s": times, "median_step_s": med, "samples_per_s": batch / med,
                "steps_per_s": 1 / med, "batch": batch,
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                "threads": torch.get_num_threads(), "loss": loss, "warmup_s": warm, "compile_s": None,
                "fell_back_to_eager": False}
    root = Path(__file__).resolve().parents[1]
    cfg = load_train_config(root / "configs" / "af_stagewise.yaml", ["init.imagenet=none"])
    torch.manual_seed(0)
    nets = Networks(cfg.nets)
    trainable = {"depth", "pose", "af"}
    _set_trainable(nets, trainable)
    fast = variant in ("fast", "fast_eager", "compiled")
    from recon import losses as L

    phi = L.photometric_impl(variant in ("fast", "compiled"))  # compiled ones compile in the warm-up step
    compiled = CompiledNetworks(nets) if variant == "compiled" else None
    if fast:
        nets.to(memory_format=torch.channels_last)
    autocast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if fast else None
    model = TrainModel(nets, cfg.method, cfg.losses, autocast=autocast, channels_last=fast, phi=phi,
                       compiled=compiled)
    params = [p for n in trainable for p in getattr(nets, n).parameters()]
    opt = torch.optim.Adam(params, lr=1e-4, betas=(0.9, 0.99))
    g = torch.Generator().manual_seed(0)
    imgs = {o: torch.rand(batch, 3, height, width, generator=g) for o in (0, -1, 1)}
    K = torch.tensor([[0.82 * width, 0, 0.5 * width], [0, 1.02 * height, 0.5 * height], [0, 0, 1.0]])
    Ks = torch.stack(intrinsics_pyramid(K, 4))[None].repeat(batch, 1, 1, 1)
    b = Batch(images=imgs, images_aug=imgs, K=Ks)
    times, warm = [], []
    for i in range(warmup + steps):
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = model(b, objective="full", trainable=tuple(sorted(trainable)))["losses"]["total"]
        loss.backward()
        opt.step()
        dt = time.perf_counter() - t
        (times if i >= warmup else warm).append(dt)
    med = statistics.median(times)
    fell_back = (compiled is not None and not compiled.compiled) or not getattr(phi, "compiled", True)
    return {"variant": variant, "step_s": times, "median_step_s": med, "samples_per_s": batch / med,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "threads": torch.get_num_threads(), "loss": float(loss), "warmup_s": warm,
            # first step minus a steady one: the one-off compilation (0 for eager variants, roughly)
            "compile_s": max(0.0, warm[0] - med) if warm else None, "fell_back_to_eager": fell_back}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--size", default="320x256")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--variant", choices=list(VARIANTS), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="variants to run (fp32 always runs: the baseline)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "train_speed.json"))
    a = ap.parse_args()
    from recon.config import parse_size

    w, h = parse_size(a.size)
    if a.variant:  # child process
        print(json.dumps(one(a.variant, a.steps, a.warmup, a.batch, w, h, a.threads)))
        return
    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None  # the machine is shared: say how busy
    results = {}
    chosen = ["fp32", *(v for v in a.variants.split(",") if v != "fp32")]
    if unknown := set(chosen) - set(VARIANTS):
        raise SystemExit(f"--variants: unknown {sorted(unknown)}; use {', '.join(VARIANTS)}")
    for variant in chosen:
        cmd = [sys.executable, __file__, "--variant", variant, "--steps", str(a.steps), "--warmup", str(a.warmup),
               "--batch", str(a.batch), "--size", a.size] + (["--threads", str(a.threads)] if a.threads else [])
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        results[variant] = json.loads(out)
        print(variant, json.dumps({k: v for k, v in results[variant].items() if k != "step_s"}), flush=True)
    import torch

    doc = {
        "benchmark": "stage-2 training step (DepthNet+PoseNet+AFNet trained, OFNet frozen), CPU",
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
                    "torch": torch.__version__,
                    "load_average_before": load_before,
                    "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None},
        "batch": a.batch, "size": [w, h], "networks": "ResNet-18, width 1.0",
        "results": results,
        "variants": {"fp32": "fp32, NCHW, eager loss",
                     "fast_eager": "bf16 autocast + channels_last, eager loss (each weight cast once per step, "
                                   "frozen OFNet on kept bf16 weights: pipelines.objective)",
                     "fast": "bf16 autocast + channels_last + torch.compile'd Phi (device.compile_losses)",
                     "compiled": "fast + torch.compile'd networks (device.compile_networks)",
                     "adapt": "the use-time adaptation's step (pipelines.adapt: DepthNet + PoseNet trained, fp32 "
                              "eager, batch AdaptConfig.batch_size; the demo model at 160x128, else random full "
                              "width)"},
        "reference": {"samples_per_s": REFERENCE_SAMPLES_PER_S, "source": "issue 5: reference stage-two step ~8.2 s at batch 4 here"},
    }
    step = {v: r["median_step_s"] for v, r in results.items()}
    if "adapt" in results:
        doc["adapt_steps_per_s"] = results["adapt"]["steps_per_s"]
        doc["adapt_step_vs_fp32_stage2_step"] = step["fp32"] / step["adapt"]
    for v in ("fast", "fast_eager", "compiled"):
        if v in results:
            doc[f"speedup_{v}_vs_fp32"] = step["fp32"] / step[v]
            if v != "fast_eager":
                doc[f"speedup_{v}_vs_reference"] = results[v]["samples_per_s"] / REFERENCE_SAMPLES_PER_S
    if "compiled" in results:
        doc["peak_rss_compiled_over_fp32"] = results["compiled"]["peak_rss_mb"] / results["fp32"]["peak_rss_mb"]
    from recon.io import write_json_atomic

    write_json_atomic(a.out, doc)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()

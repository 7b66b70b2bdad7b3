"""Benchmark of use-time adaptation (``recon run --adapt``): depth Abs Rel and held-out errors.

    .venv/bin/python benchmarks/adapt.py                       # colon 201 + abdomen 202, sinus_dev
    .venv/bin/python benchmarks/adapt.py --scenes colon --networks depth-pose depth-pose-af

Held-out synthetic sequences (``recon.synth.generate``, seeds never used for training or tuning:
the demo model was trained on seeds 11-16, validated on 101; the adaptation's learning rate was
chosen on colon 201, so abdomen 202 and the real clip are the untouched ones): 90 frames, 160x128,
lighting ``severe``, scenes colon (seed 201) and abdomen (seed 202). For each, one ``recon run``
with the demo weights and one per ``--networks`` choice with ``--adapt`` at the default budget
(cache off); GT is used only by the run's evaluation after the fact (depth Abs Rel, per-frame
median scaling; ATE). The adaptation itself never opens a GT file (``tests/test_adapt.py``).

Real frames (``--sinus``, default ``../shared/realdata/sinus_dev``; never copied into the repo):
35 frames of in-vivo sinus endoscopy, its field-of-view mask resized to the working size and
passed to the adaptation: held-out photometric error and depth consistency before / after.

Timings on the shared 2-core machine are noisy (other processes compete for the cores). JSON to
``benchmarks/results/adapt.json`` with the command, the CPU (``lscpu``) and the numbers.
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

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

SCENES = {"colon": 201, "abdomen": 202}
SINUS_INTRINSICS = "677.171,677.171,872.127,471.918"  # camera_intrinsics_per_view (fx, fy, cx, cy at 1920x1080)
SINUS_FRAMES = 35  # the folder also holds the mask images, which are not frames


def _machine() -> dict:
    import torch

    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
    except OSError:
        lscpu = ""
    model = next((l.split(":", 1)[1].strip() for l in lscpu.splitlines() if l.startswith("Model name")), "?")
    flags = next((l.split(":", 1)[1].split() for l in lscpu.splitlines() if l.startswith("Flags")), [])
    return {"cpu": model, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "bf16_flags": [f for f in flags if "bf16" in f or "amx" in f], "python": platform.python_version(),
            "torch": torch.__version__, "loadavg_at_start": [round(x, 2) for x in os.getloadavg()]}


def _sequence(data: Path, scene: str, seed: int, frames: int, size: tuple[int, int]) -> Path:
    from recon.synth import SynthConfig, generate, sequence_is_current

    folder = data / f"adapt-{scene}-severe-{seed}"
    if not sequence_is_current(folder):
        generate(SynthConfig(scene=scene, lighting="severe", frames=frames, width=size[0], height=size[1],
                             seed=seed), folder, progress=False, overwrite=True)
    return folder


def _run(sequence: Path, out: Path, adapt: str | None, steps: int | None) -> dict:
    from pipelines.adapt_config import AdaptConfig
    from pipelines.reconstruct import reconstruct
    from pipelines.run_config import RecordingConfig, RunConfig

    cfg = RunConfig(sequence=str(sequence), out=str(out), progress=False, verbose=False,
                    recording=RecordingConfig(enabled=False), adapt=adapt is not None,
                    adaptation=AdaptConfig(networks=adapt or "depth-pose", steps=steps, cache=False))
    t0 = time.perf_counter()
    s = reconstruct(cfg)
    wall = time.perf_counter() - t0
    d = s.to_dict()
    ev = d["evaluation"]
    row = {"adapt": adapt, "wall_s": round(wall, 1), "abs_rel": ev["depth"]["abs_rel"], "a1": ev["depth"]["a1"],
           "ate_sim3": ev.get("pose", {}).get("ate_sim3"), "quality": d["quality"]}
    if adapt is not None:
        a = d["adaptation"]
        row.update(accepted=a["accepted"], reason=a["reason"], steps=a["steps"], train_s=a["seconds"],
                   heldout_before=a["heldout_before"]["mean"], heldout_after=a["heldout_after"]["mean"],
                   consistency_before=a["consistency_before"], consistency_after=a["consistency_after"])
        # GT only here, after the fact: what the adapted networks' depth would score even when the gate refused it
    return row


def _sinus(folder: Path, steps: int | None, networks: str) -> dict:
    import cv2
    import torch

    from pipelines.adapt import adapt_sequence
    from pipelines.adapt_config import AdaptConfig
    from recon.checkpoints import load_weights
    from recon.data import open_sequence
    from pipelines.run_plan import DEMO_WEIGHTS

    seq = open_sequence(str(folder), intrinsics=SINUS_INTRINSICS)
    weights = load_weights(DEMO_WEIGHTS)
    size = weights.input_size
    raw = cv2.imread(str(folder / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.resize(raw, size, interpolation=cv2.INTER_AREA) > 250  # a working pixel is valid when all of it is
    row: dict = {"frames": SINUS_FRAMES, "size": list(size), "masked_share": float(1 - mask.mean())}
    for name, m in (("with_mask", mask), ("without_mask", None)):
        t0 = time.perf_counter()
        out = adapt_sequence(seq, weights, AdaptConfig(steps=steps, networks=networks, cache=False), size=size,
                             frames=SINUS_FRAMES, mask=m, device=torch.device("cpu"))
        row[name] = {"accepted": out.accepted, "reason": out.reason, "steps": out.steps,
                     "train_s": round(out.seconds, 1), "wall_s": round(time.perf_counter() - t0, 1),
                     "heldout_before": out.before.to_dict(), "heldout_after": out.after.to_dict(),
                     "consistency_before": out.consistency_before.to_dict(),
                     "consistency_after": out.consistency_after.to_dict()}
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES))
    p.add_argument("--networks", nargs="+", default=["depth-pose"], choices=["depth-pose", "depth-pose-af"])
    p.add_argument("--af-scenes", nargs="*", default=["colon"], help="scenes that also try depth-pose-af")
    p.add_argument("--steps", type=int, default=None, help="adaptation steps (default: the default budget)")
    p.add_argument("--frames", type=int, default=90)
    p.add_argument("--data", default=None, help="where the synthetic sequences are (generated when missing)")
    p.add_argument("--sinus", default=str(REPO.parent / "shared" / "realdata" / "sinus_dev"))
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "adapt.json"))
    args = p.parse_args(argv)

    data = Path(args.data or tempfile.mkdtemp(prefix="recon-adapt-bench-"))
    work = Path(tempfile.mkdtemp(prefix="recon-adapt-runs-"))
    result = {"command": " ".join([Path(sys.executable).name, *sys.argv]), "machine": _machine(),
              "note": "shared 2-core machine: timings are noisy", "sequences": {}}
    for scene in args.scenes:
        seq = _sequence(data, scene, SCENES[scene], args.frames, (160, 128))
        rows = [_run(seq, work / f"{scene}-plain", None, None)]
        nets = list(args.networks) + (["depth-pose-af"] if scene in args.af_scenes and "depth-pose-af"
                                      not in args.networks else [])
        for n in nets:
            rows.append(_run(seq, work / f"{scene}-{n}", n, args.steps))
        result["sequences"][f"{scene}-severe-{SCENES[scene]}"] = rows
        print(json.dumps({scene: [{k: r.get(k) for k in ("adapt", "abs_rel", "heldout_before", "heldout_after",
                                                          "accepted", "wall_s", "train_s")} for r in rows]}),
              flush=True)
    sinus = Path(args.sinus)
    if sinus.is_dir():
        result["sinus_dev"] = _sinus(sinus, args.steps, args.networks[0])
        print(json.dumps({"sinus_dev": {k: (v if not isinstance(v, dict) else
                                            {kk: v[kk] for kk in ("accepted", "reason", "wall_s")})
                                        for k, v in result["sinus_dev"].items()}}), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

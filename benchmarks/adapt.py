"""Benchmark of use-time adaptation (``recon run --adapt``): depth Abs Rel and held-out errors.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt.py     # colon 201 + abdomen 202, sinus_dev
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

The sinus adaptation is numerically sensitive: the same 100 steps gave sparse Abs Rel 0.075 in a
fresh process and 0.256 when run after the synthetic runs in one process (bit-identical inputs,
some library state of the earlier runs changing the float rounding), so it runs first and a second
data-order seed shows the spread; the synthetic clips' results did not move between such runs.

Run it with ``OMP_NUM_THREADS=1`` on a shared machine: with two threads and other processes on the
two cores a step took 5-15 s instead of 0.3-0.7 s (the threads wait for each other), and one such
run did not finish.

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
    row["quality_vs_gt"] = _quality_vs_gt(out, sequence, d["quality"])
    if adapt is not None:
        a = d["adaptation"]
        row.update(accepted=a["accepted"], reason=a["reason"], steps=a["steps"], train_s=a["seconds"],
                   heldout_before=a["heldout_before"]["mean"], heldout_after=a["heldout_after"]["mean"],
                   consistency_before=a["consistency_before"], consistency_after=a["consistency_after"])
        # GT only here, after the fact: what the adapted networks' depth would score even when the gate refused it
    return row


def _sfm(folder: Path):
    """(points (P, 3), poses (F, 4, 4) as stored, views per point [list of frame numbers], frame numbers)
    of the sinus clip's SfM files (README of realdata)."""
    import re

    text = (folder / "motion.yaml").read_text()
    nums = [float(x) for x in re.findall(r"[xyzw]:\s*(-?[0-9.eE+-]+)", text)]
    poses = []
    for k in range(0, len(nums) - 6, 7):
        (x, y, z), (qx, qy, qz, qw) = nums[k:k + 3], nums[k + 3:k + 7]
        from recon.geometry import quaternion_xyzw_to_matrix_np

        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quaternion_xyzw_to_matrix_np(np.array([qx, qy, qz, qw])), [x, y, z]
        poses.append(T)
    lines = (folder / "structure.ply").read_text().splitlines()
    start = lines.index("end_header") + 1
    n = int(next(l.split()[-1] for l in lines if l.startswith("element vertex")))
    points = np.array([[float(v) for v in l.split()[:3]] for l in lines[start:start + n]])
    views, cur = [], None
    for tok in (folder / "view_indexes_per_point").read_text().split():
        if tok == "-1":
            cur = []
            views.append(cur)
        else:
            cur.append(int(tok))
    frames = [int(x) for x in (folder / "selected_indexes").read_text().split()]
    return points, np.array(poses), views[:len(points)], frames


def _sparse_abs_rel(folder: Path, seq, networks, size, mask_full) -> dict:
    """Median-scaled depth Abs Rel of ``networks`` at the SfM points each frame sees (sparse GT of
    arbitrary scale: the per-frame median ratio removes it). The poses' direction (camera-to-world
    or world-to-camera) is the one that puts a view's listed points in front of it and in its mask."""
    import torch

    from recon.geometry import disp_to_depth, invert_transform_np

    points, poses, views, frames = _sfm(folder)
    K = np.array([[677.171, 0, 872.127], [0, 677.171, 471.918], [0, 0, 1.0]])
    Hf, Wf = mask_full.shape

    def cam_points(T_cam_world, idx):
        return points[idx] @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]

    def in_mask(pc):
        z = pc[:, 2]
        uv = pc[:, :2] / np.maximum(z[:, None], 1e-9) @ K[:2, :2].T + K[:2, 2]
        u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        ok = (z > 0) & (u >= 0) & (u < Wf) & (v >= 0) & (v < Hf)
        ok[ok] &= mask_full[v[ok], u[ok]]
        return ok, uv, z

    seen = [[p for p, vs in enumerate(views) if f in vs] for f in frames]
    score = {}
    for name, conv in (("camera_to_world", invert_transform_np), ("world_to_camera", lambda T: T)):
        score[name] = float(np.mean([in_mask(cam_points(conv(poses[i]), seen[i]))[0].mean() for i in range(len(frames))]))
    direction = max(score, key=score.get)
    conv = invert_transform_np if direction == "camera_to_world" else (lambda T: T)
    W, H = size
    rel = []
    for i in range(len(frames)):
        ok, uv, z = in_mask(cam_points(conv(poses[i]), seen[i]))
        if ok.sum() < 5:
            continue
        img = torch.from_numpy(np.ascontiguousarray(seq.frame(i, size=size).image)).permute(2, 0, 1)[None]
        with torch.no_grad():
            d = disp_to_depth(networks.depth(img).disp[0])[1][0, 0].numpy()
        u = np.clip((uv[ok, 0] * W / Wf).astype(int), 0, W - 1)
        v = np.clip((uv[ok, 1] * H / Hf).astype(int), 0, H - 1)
        pred, gt = d[v, u], z[ok]
        pred = pred * np.median(gt) / np.median(pred)
        rel.append(float(np.mean(np.abs(pred - gt) / gt)))
    return {"abs_rel": float(np.mean(rel)), "frames": len(rel), "pose_direction": direction,
            "points_in_view_share": score}


def _quality_vs_gt(out: Path, sequence: Path, quality: dict) -> dict:
    """How well the GT-free per-frame consistency tells the frames' real depth error: Spearman
    correlation of each keyframe's consistency median (and share) with its median-scaled depth
    Abs Rel against GT (from the run's depth.npz, GT valid in (1e-3, 150) mm), and the mean Abs Rel
    of the doubtful frames against the others."""
    from scipy.stats import spearmanr

    from recon.data import open_sequence

    seq, z = open_sequence(str(sequence)), np.load(out / "depth.npz")
    rel = {}
    for d, f in zip(z["depth"], z["frames"]):
        gt = seq.frame(int(f), size=(d.shape[1], d.shape[0]), with_depth=True).depth
        ok = (gt > 1e-3) & (gt < 150) & (d > 0)
        p = d[ok] * np.median(gt[ok]) / np.median(d[ok])
        rel[int(f)] = float(np.mean(np.abs(p - gt[ok]) / gt[ok]))
    c = quality["consistency"]
    rows = [(f, m, s) for f, m, s in zip(c["frames"], c["per_frame_median"], c["per_frame_share"])
            if m is not None and f in rel]
    a = np.array([rel[f] for f, _, _ in rows])
    doubtful = set(quality["doubtful_frames"])
    return {"spearman_median_vs_abs_rel": float(spearmanr([m for _, m, _ in rows], a).correlation),
            "spearman_share_vs_abs_rel": float(spearmanr([s for _, _, s in rows], a).correlation),
            "abs_rel_doubtful": float(np.mean([rel[f] for f in doubtful if f in rel])) if doubtful else None,
            "abs_rel_others": float(np.mean([rel[f] for f, _, _ in rows if f not in doubtful])),
            "doubtful": len(doubtful), "frames": len(rows)}


def _sinus(folder: Path, steps: int | None, networks: str) -> dict:
    import cv2
    import torch

    from pipelines.adapt import adapt_sequence, cache_dir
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
    full_mask = raw > 127
    row["sparse_before"] = _sparse_abs_rel(folder, seq, weights.networks, size, full_mask)
    for name, m, seed in (("with_mask", mask, 0), ("with_mask_seed1", mask, 1), ("without_mask", None, 0)):
        t0 = time.perf_counter()
        out = adapt_sequence(seq, weights, AdaptConfig(steps=steps, networks=networks, seed=seed), size=size,
                             frames=SINUS_FRAMES, mask=m, device=torch.device("cpu"))
        adapted = load_weights(cache_dir() / f"{out.key}.ckpt").networks  # kept even when the gate refused them
        row[name] = {"accepted": out.accepted, "reason": out.reason, "steps": out.steps,
                     "train_s": round(out.seconds, 1), "wall_s": round(time.perf_counter() - t0, 1),
                     "heldout_before": out.before.to_dict(), "heldout_after": out.after.to_dict(),
                     "consistency_before": out.consistency_before.to_dict(),
                     "consistency_after": out.consistency_after.to_dict(),
                     "sparse_after": _sparse_abs_rel(folder, seq, adapted, size, full_mask)}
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
    os.environ["RECON_CACHE"] = tempfile.mkdtemp(prefix="recon-adapt-cache-")  # fresh: every adaptation trains
    work = Path(tempfile.mkdtemp(prefix="recon-adapt-runs-"))
    from recon.provenance import display_path  # no machine paths in results

    shown = [display_path(x) if Path(x).is_absolute() else x for x in sys.argv[1:]]
    result = {"command": " ".join(["python", "benchmarks/adapt.py", *shown]), "machine": _machine(),
              "note": "shared 2-core machine: timings are noisy", "sequences": {}}
    sinus = Path(args.sinus)
    if sinus.is_dir():  # first: its 100 steps are sensitive to the process's numeric state (module docstring)
        result["sinus_dev"] = _sinus(sinus, args.steps, args.networks[0])
        print(json.dumps({"sinus_dev": {k: (v if not isinstance(v, dict) or "accepted" not in v else
                                            {kk: v[kk] for kk in ("accepted", "reason", "wall_s")})
                                        for k, v in result["sinus_dev"].items()}}), flush=True)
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
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

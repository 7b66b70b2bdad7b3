"""recon run on real endoscopy as a user runs it: frames + intrinsics, nothing else.

    .venv/bin/python benchmarks/sinus.py [--sinus ../shared/realdata/sinus_dev] [--out benchmarks/results/sinus.json]

The 35 in-vivo sinus frames of ``../shared/realdata/sinus_dev`` (1920x1080, circular field of view;
never copied into the repository) through ``recon run`` with the default ``--mask auto`` and
``--fit crop``, once without and once with ``--adapt`` (cache off). The clip's own reference data is
used only here, after the runs:

* the detected field of view against ``undistorted_mask.bmp`` (IoU at the native size, from the
  run's ``mask.png`` mapped back through the working view, and the detector's own native mask);
* sparse depth: median-scaled Abs Rel of the run's ``depth.npz`` at the structure-from-motion points
  each frame sees (arbitrary SfM scale: the per-frame median ratio removes it), next to a constant
  depth map (what median scaling alone gives);
* the dark border in the mesh: mesh vertices that project inside the reference field of view of no
  frame (with the run's own poses and K_working).

JSON with the command, the CPU and the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))

from adapt import SINUS_INTRINSICS, _sfm  # noqa: E402  (the clip's SfM reader and intrinsics)

K_NATIVE = np.array([[677.171, 0, 872.127], [0, 677.171, 471.918], [0, 0, 1.0]])


def _run(sinus: Path, out: Path, adapt: bool) -> dict:
    cmd = [sys.executable, "-m", "recon", "run", "--sequence", str(sinus), "--intrinsics", SINUS_INTRINSICS,
           "--out", str(out), "--no-progress", "--no-recording"] + (["--adapt", "--no-adapt-cache"] if adapt else [])
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(cmd, check=True, cwd=REPO, env=env, capture_output=True, text=True)
    return json.loads((out / "summary.json").read_text())


def _view_map(summary: dict):
    b, (W, H) = summary["view"]["box"], summary["view"]["size"]
    sx, sy = W / b["width"], H / b["height"]
    return b["x0"], b["y0"], sx, sy, W, H


def _native_mask_from_working(mask_png: Path, summary: dict, native: tuple[int, int]) -> np.ndarray:
    m = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE) > 127
    full = np.zeros((native[1], native[0]), bool)
    box = summary["view"]["box"]
    up = cv2.resize(m.astype(np.uint8), (box["width"], box["height"]), interpolation=cv2.INTER_NEAREST) > 0
    full[box["y0"]:box["y0"] + box["height"], box["x0"]:box["x0"] + box["width"]] = up
    return full


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _sparse(sinus: Path, run: Path, summary: dict, gt_mask: np.ndarray) -> dict:
    from recon.geometry import invert_transform_np

    points, poses, views, frames = _sfm(sinus)
    x0, y0, sx, sy, W, H = _view_map(summary)
    with np.load(run / "depth.npz") as z:
        depth, dframes = z["depth"], list(z["frames"])
    Hf, Wf = gt_mask.shape

    def project(T_cam_world, idx):
        pc = points[idx] @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        uv = pc[:, :2] / np.maximum(pc[:, 2:3], 1e-9) @ K_NATIVE[:2, :2].T + K_NATIVE[:2, 2]
        return uv, pc[:, 2]

    seen = [[p for p, vs in enumerate(views) if f in vs] for f in frames]

    def inside_share(conv):
        shares = []
        for i in range(len(frames)):
            uv, z = project(conv(poses[i]), seen[i])
            u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
            ok = (z > 0) & (u >= 0) & (u < Wf) & (v >= 0) & (v < Hf)
            ok[ok] &= gt_mask[v[ok], u[ok]]
            shares.append(ok.mean())
        return float(np.mean(shares))

    conv = max((invert_transform_np, lambda T: T), key=inside_share)
    rel, flat = [], []
    for i in range(len(frames)):
        uv, z = project(conv(poses[i]), seen[i])
        k = dframes.index(i) if i in dframes else None
        if k is None:
            continue
        u = np.floor((uv[:, 0] - x0) * sx).astype(int)
        v = np.floor((uv[:, 1] - y0) * sy).astype(int)
        ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = np.zeros(len(z))
        d[ok] = depth[k][v[ok], u[ok]]
        ok &= np.isfinite(d) & (d > 0)
        if ok.sum() < 5:
            continue
        pred, gt = d[ok], z[ok]
        pred = pred * np.median(gt) / np.median(pred)
        rel.append(float(np.mean(np.abs(pred - gt) / gt)))
        flat.append(float(np.mean(np.abs(np.median(gt) - gt) / gt)))
    return {"abs_rel": float(np.mean(rel)), "constant_depth_abs_rel": float(np.mean(flat)), "frames": len(rel)}


def _border_vertices(run: Path, summary: dict, gt_mask: np.ndarray) -> dict:
    """Mesh vertices inside the reference field of view of no frame (with the run's poses)."""
    import trimesh

    from recon.trajectory import read_trajectory

    mesh = trimesh.load(run / "mesh.ply", process=False)
    V = np.asarray(mesh.vertices, np.float64)
    traj = read_trajectory(run / "trajectory.txt")
    T_wc = traj.T_world_cam.copy()
    if summary["units"]["name"] != "mm":  # the file holds relative units where TUM has metres; read as m -> mm
        T_wc[:, :3, 3] /= 1000.0
    K = np.array(summary["view"]["K_working"])
    x0, y0, sx, sy, W, H = _view_map(summary)
    Hf, Wf = gt_mask.shape
    seen = np.zeros(len(V), bool)
    for T in T_wc:
        Tcw = np.linalg.inv(T)
        pc = V @ Tcw[:3, :3].T + Tcw[:3, 3]
        z = pc[:, 2]
        uv = pc[:, :2] / np.maximum(z[:, None], 1e-12) @ K[:2, :2].T + K[:2, 2]
        un, vn = np.rint(uv[:, 0] / sx + x0).astype(int), np.rint(uv[:, 1] / sy + y0).astype(int)
        ok = (z > 0) & (un >= 0) & (un < Wf) & (vn >= 0) & (vn < Hf)
        ok[ok] &= gt_mask[vn[ok], un[ok]]
        seen |= ok
    return {"vertices": int(len(V)), "outside_every_view": int((~seen).sum()),
            "outside_share": float((~seen).mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sinus", default=str(REPO.parent / "shared" / "realdata" / "sinus_dev"))
    p.add_argument("--work", default=None, help="run folders (default: a fresh temporary folder)")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "sinus.json"))
    args = p.parse_args(argv)
    import tempfile

    sinus = Path(args.sinus)
    work = Path(args.work or tempfile.mkdtemp(prefix="recon-sinus-bench-"))
    if not sinus.is_dir():
        print(f"{sinus}: not found; nothing measured", file=sys.stderr)
        return 2
    raw = cv2.imread(str(sinus / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE)
    gt_mask = raw > 127
    result = {"command": "python benchmarks/sinus.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])),
              "machine": {"cpu": _cpu(), "python": platform.python_version()}, "clip": "sinus_dev (35 frames)",
              "runs": {}}
    for name, adapt in (("plain", False), ("adapt", True)):
        out = work / name
        s = _run(sinus, out, adapt)
        native = _native_mask_from_working(out / "mask.png", s, tuple(s["view"]["frame_size"]))
        row = {"mask_iou_native_via_working": _iou(native, gt_mask), "fov": s["fov"], "view": s["view"],
               "sparse_depth": _sparse(sinus, out, s, gt_mask), "mesh": _border_vertices(out, s, gt_mask),
               "quality": {k: v for k, v in (s.get("quality") or {}).items() if k != "consistency"},
               "consistency_share": (s.get("quality") or {}).get("consistency", {}).get("share"),
               "adaptation": {k: v for k, v in s.get("adaptation", {}).items() if k in ("accepted", "reason", "steps")},
               "seconds": s["total_s"]}
        result["runs"][name] = row
        print(name, json.dumps({k: row[k] for k in ("mask_iou_native_via_working", "sparse_depth", "mesh",
                                                     "consistency_share", "adaptation", "seconds")}))
    from recon.fov import fov_of_sequence
    from recon.data import open_sequence

    fov = fov_of_sequence(open_sequence(str(sinus), intrinsics=SINUS_INTRINSICS))
    result["mask_iou_native"] = _iou(fov.mask, gt_mask)
    print("detector IoU at the native size", round(result["mask_iou_native"], 4))
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def _cpu() -> str:
    try:
        return next(l.split(":", 1)[1].strip() for l in subprocess.run(["lscpu"], capture_output=True, text=True)
                    .stdout.splitlines() if l.startswith("Model name"))
    except (OSError, StopIteration):
        return platform.processor()


if __name__ == "__main__":
    sys.exit(main())

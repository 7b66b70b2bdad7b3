"""Benchmark of ``recon run --fit``: crop vs pad for frames of another aspect than the network's.

    .venv/bin/python benchmarks/fov_fit.py                      # 2 scenes x {none, circle} x seeds 0-2
    .venv/bin/python benchmarks/fov_fit.py --seeds 0 --scenes colon

The clips are 16:9 with square pixels, the case of a user's HD endoscope: ``recon synth`` renders
560x448 (its SCARED-normalised K, fx = 0.82 W and fy = 1.02 H, has square pixels only at 5:4) and
the tree is cut to the middle 560x316 rows (images, GT XYZ, the field-of-view mask; cy shifted in
the calibration), with and without ``--fov circle`` (a disc of radius 0.47 x 448 px, wider than the
cut's height, as in real scopes). Each clip is reconstructed with the shipped demo model (160x128,
5:4), ``--fit crop`` and ``--fit pad``, GT per-frame median scale; the JSON holds depth abs_rel
(over the evaluated pixels inside the field of view and the working box), Sim(3) ATE, mesh
accuracy / completeness and the share of the field of view kept, per run and as means over seeds.
JSON to ``benchmarks/results/fov_fit.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

W, H, CUT_H = 560, 448, 316


def cut_tree(src: Path, out: Path, height: int) -> np.ndarray:
    """Copy the SCARED tree ``src`` into ``out`` keeping the middle ``height`` rows; returns K (3, 3)."""
    import glob

    import cv2
    import tifffile

    from recon.synth import STEREO_BASELINE_MM
    from recon.synth.writer import write_calibration

    shutil.copytree(src, out)
    meta = json.loads((out / "sequence.json").read_text())
    y0 = (int(meta["height"]) - height) // 2
    pngs = glob.glob(str(out / "image_02/data/*.png")) + [str(p) for p in out.glob("fov_mask.png")]
    for p in pngs:
        cv2.imwrite(p, cv2.imread(p, cv2.IMREAD_UNCHANGED)[y0:y0 + height])
    for p in glob.glob(str(out / "image_02/data/groundtruth/*.tiff")):
        tifffile.imwrite(p, np.ascontiguousarray(tifffile.imread(p)[y0:y0 + height]), photometric="rgb")
    K = np.array(meta["K"], np.float64)
    K[1, 2] -= y0
    write_calibration(out / "endoscope_calibration.yaml", K, STEREO_BASELINE_MM)
    for p in glob.glob(str(out / "image_02/data/frame_data/*.json")):
        d = json.loads(Path(p).read_text())
        d["camera-calibration"]["KL"] = d["camera-calibration"]["KR"] = K.tolist()
        Path(p).write_text(json.dumps(d))
    meta.update(height=height, K=K.tolist())
    meta["config"]["height"] = height
    (out / "sequence.json").write_text(json.dumps(meta, indent=2))
    return K


def run_one(clip: Path, fit: str, out: Path) -> dict:
    from pipelines.reconstruct import RunConfig, reconstruct
    from pipelines.run_config import RecordingConfig

    s = reconstruct(RunConfig(sequence=str(clip), out=str(out), fit=fit, progress=False, verbose=False,
                              recording=RecordingConfig(enabled=False)))
    d = s.to_dict()
    ev, view, fov, tracking = d["evaluation"], d["view"], d["fov"], d["tracking"]
    abs_rel = ev["depth"]["abs_rel"]
    return {"fit": fit, "abs_rel": abs_rel.get("mean") if isinstance(abs_rel, dict) else abs_rel,
            "ate_sim3_mm": ev["pose"]["ate_sim3"], "mesh_accuracy_mm": ev["mesh"]["accuracy"],
            "mesh_completeness_mm": ev["mesh"]["completeness"], "view_kept": view.get("view_kept"),
            "masked_share_working": fov.get("masked_share_working"), "box": view.get("box"),
            "K_working": view.get("K_working"), "tracked": tracking.get("tracked"),
            "fallbacks": tracking.get("fallbacks")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scenes", nargs="+", default=["abdomen", "colon"])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "fov_fit.json"))
    args = ap.parse_args()

    from recon.synth import SynthConfig, generate

    runs = []
    with tempfile.TemporaryDirectory(prefix="fov_fit_") as tmp:
        tmp = Path(tmp)
        for seed in args.seeds:
            for scene in args.scenes:
                for fov in ("none", "circle"):
                    full = tmp / f"{scene}_{fov}_{seed}_full"
                    generate(SynthConfig(scene=scene, fov=fov, frames=args.frames, width=W, height=H, seed=seed),
                             full, progress=False)
                    clip = tmp / f"{scene}_{fov}_{seed}"
                    cut_tree(full, clip, CUT_H)
                    for fit in ("crop", "pad"):
                        r = {"scene": scene, "fov": fov, "seed": seed,
                             **run_one(clip, fit, tmp / f"run_{scene}_{fov}_{seed}_{fit}")}
                        runs.append(r)
                        print(json.dumps({k: r[k] for k in ("scene", "fov", "seed", "fit", "abs_rel", "ate_sim3_mm",
                                                           "mesh_accuracy_mm", "view_kept")}), flush=True)
    means = {}
    for r in runs:
        means.setdefault(f"{r['scene']}/{r['fov']}/{r['fit']}", []).append(r)
    summary = {k: {m: float(np.mean([x[m] for x in v])) for m in ("abs_rel", "ate_sim3_mm", "mesh_accuracy_mm",
                                                                   "mesh_completeness_mm", "view_kept")}
               for k, v in means.items()}
    result = {"benchmark": "fov_fit", "clip": f"{W}x{H} renders cut to {W}x{CUT_H} (16:9, square pixels)",
              "model": "recon/assets/demo.ckpt (160x128)", "frames": args.frames, "seeds": args.seeds,
              "means": summary, "runs": runs}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

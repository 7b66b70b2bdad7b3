#!/usr/bin/env bash
# Depth accuracy of the shipped demo model (recon/assets/demo.ckpt) on held-out synthetic
# sequences (seeds 101, 102: abdomen, made by scripts/make_demo_model.sh; 103: colon; none used for training), with
# Table 2's metrics and per-frame median scaling, next to a flat (constant-depth) prediction as a
# floor: median scaling alone already scores well where depth varies little within a frame.
#   [WEIGHTS=CKPT] scripts/eval_demo_model.sh [OUT_DIR]     (default recon/assets/demo.ckpt, runs/demo-eval)
set -euo pipefail
cd "$(dirname "$0")/.."
RECON=${RECON:-.venv/bin/recon}
PY=${PY:-.venv/bin/python}
ROOT=${RECON_DATA:-data}
OUT=${1:-runs/demo-eval}
WEIGHTS=${WEIGHTS:-recon/assets/demo.ckpt}
mkdir -p "$OUT"
# the colon (seed 103, severe): a scene the stage-B model saw, on a seed it did not
[ -f "$ROOT/synthetic/demo-val-colon-severe-103/sequence.json" ] || "$RECON" synth \
  --out "$ROOT/synthetic/demo-val-colon-severe-103" --scene colon --lighting severe --seed 103 --frames 100 \
  --size 160x128 --no-progress --overwrite
for name in demo-val-endoscope-101 demo-val-severe-102 demo-val-colon-severe-103; do
  rm -rf "$OUT/$name"
  "$RECON" predict --weights "$WEIGHTS" --input "$ROOT/synthetic/$name/image_02/data" \
    --out "$OUT/$name" --size 160x128
  "$PY" -c "import numpy as np, sys; d = np.load(sys.argv[1]); np.save(sys.argv[2], np.ones_like(d))" \
    "$OUT/$name/depth.npy" "$OUT/$name-flat.npy"
  "$RECON" eval-depth --pred "$OUT/$name/depth.npy" --gt "$ROOT/synthetic/$name" --compare "$OUT/$name-flat.npy" \
    --json "$OUT/$name.json"
done

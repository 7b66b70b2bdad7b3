#!/usr/bin/env bash
# Regenerate the shipped demo model recon/assets/demo.ckpt, in two stages:
#   A (configs/demo.yaml): the AF stage-wise recipe from scratch on six synthetic abdomen sequences;
#   B (configs/demo_more.yaml): A fine-tuned on twelve more: abdomen and colon, lightings endoscope,
#     severe and wet, half of them seen through a scope's circular field of view (masked in training).
#   scripts/make_demo_model.sh [RUN_DIR]        (default runs/demo; needs ./data writable or $RECON_DATA)
#   FROM=CKPT scripts/make_demo_model.sh        (skip stage A: fine-tune CKPT, e.g. a stage-A model)
set -euo pipefail
cd "$(dirname "$0")/.."
RECON=${RECON:-.venv/bin/recon}
PY=${PY:-.venv/bin/python}
ROOT=${RECON_DATA:-data}
RUN=${1:-runs/demo}
FROM=${FROM:-}
synth() {  # name lighting seed [scene [fov]]
  local out="$ROOT/synthetic/$1"
  # regenerate when missing or made by another generator version / frame count
  if ! "$PY" -c "import sys; from recon.synth import sequence_is_current as c; sys.exit(0 if c(sys.argv[1], 100) else 1)" "$out"
  then
    "$RECON" synth --out "$out" --lighting "$2" --seed "$3" --scene "${4:-abdomen}" --fov "${5:-none}" \
      --frames 100 --size 160x128 --no-progress --overwrite
  fi
}
synth demo-train-endoscope-11 endoscope 11
synth demo-train-severe-12 severe 12
synth demo-train-endoscope-13 endoscope 13
synth demo-train-severe-14 severe 14
synth demo-train-endoscope-15 endoscope 15
synth demo-train-severe-16 severe 16
synth demo-val-endoscope-101 endoscope 101
synth demo-val-severe-102 severe 102
seed=21
for scene in abdomen colon; do
  for lighting in endoscope severe wet; do
    synth "demo-more-$scene-$lighting-$seed" "$lighting" "$seed" "$scene" none; seed=$((seed + 1))
    synth "demo-more-$scene-$lighting-fov-$seed" "$lighting" "$seed" "$scene" circle; seed=$((seed + 1))
  done
done
if [ -z "$FROM" ]; then
  "$RECON" train --config configs/demo.yaml --out "$RUN" --no-progress
  FROM="$RUN/final.ckpt"
fi
"$RECON" train --config configs/demo_more.yaml --out "$RUN-more" --no-progress "init.weights=$FROM"
"$PY" - "$RUN-more" <<'PYEOF'
import sys
from pathlib import Path
from recon.checkpoints import load_networks, safe_load, save_checkpoint
run = Path(sys.argv[1])
networks, info = load_networks(run / "final.ckpt")
save_checkpoint("recon/assets/demo.ckpt", networks, info["config"])  # networks + config, no optimiser state
print("wrote recon/assets/demo.ckpt")
PYEOF

# The baseline (baseline.yaml) with the GT camera motion, up to scale, in place of PoseNet's (method.motion:
# oracle): DepthNet alone is trained. With full_gt_motion and oracle_af_no_v_gt_motion it asks
# whether depth learning is limited by PoseNet or by the objective, and what calibration buys once
# the motion is right (research/scripts/objective_gap.py found PoseNet's rotations ~10x too small in the
# CPU ablation). Needs training sequences with GT poses. Ground truth at training time: an
# experiment, never a model to ship.
base: ../../configs/baseline.yaml
plugins: [research.oracles]  # registers method.appearance / method.motion "oracle"
name: baseline_gt_motion
method: {motion: oracle}
stages:
  - {name: stage2, objective: full, train: [depth], epochs: 20}

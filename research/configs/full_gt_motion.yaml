# The full model (full.yaml: AM + CM + L_rs + L_ax) with the GT camera motion in place of PoseNet's
# (method.motion: oracle); see baseline_gt_motion.yaml. An experiment, never a model to ship.
base: ../../configs/full.yaml
plugins: [research.oracles]  # registers method.appearance / method.motion "oracle"
name: full_gt_motion
method: {motion: oracle}
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, af], epochs: 20}

# Oracle AF without V (oracle_af_no_v.yaml: the GT brightness change calibrates the target) with the
# GT camera motion in place of PoseNet's (method.motion: oracle): the bound of what calibration buys
# when neither the motion nor AFNet can be wrong; see baseline_gt_motion.yaml. Experiments only.
base: oracle_af_no_v.yaml
plugins: [research.oracles]  # registers method.appearance / method.motion "oracle"
name: oracle_af_no_v_gt_motion
method: {motion: oracle}
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth], epochs: 20}

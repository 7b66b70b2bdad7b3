# Table 5 / 6 / 7 ID 1: the baseline, Monodepth2-style DepthNet + PoseNet: no AF, no OF (one stage).
base: af_stagewise.yaml
name: baseline
method: {use_af: false, use_cm: false, use_visibility: false, use_rs: false, use_ax: false}
stages:
  - {name: stage2, objective: full, train: [depth, pose], epochs: 20}

# Table 6 ID 4: A(Y) in place of the appearance module: CM + L_ax, no AFNet. The affine transform
# is applied to the warped and to the registered source; L_ax = |target - (a * registered + b)|, masked by V.
base: af_stagewise.yaml
name: d3vo_cm_ax
method: {use_af: false, use_rs: false, use_ax: true, brightness: d3vo}
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose, affine], epochs: 20}

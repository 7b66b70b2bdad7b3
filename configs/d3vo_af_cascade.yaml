# Table 6 ID 7: cascade A(Y) -> AF: the affine transform pre-aligns the registered source (AFNet's
# input, L_ax) and the warped source; AFNet handles the remaining, non-linear part.
base: af_stagewise.yaml
name: d3vo_af_cascade
method: {brightness: d3vo}
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose, af, affine], epochs: 20}

# Table 6 ID 2: baseline + D3VO's affine brightness transformer A(Y): a small pseudo-Siamese net
# predicts per-image a, b from [source, target]; the warped source becomes a * I + b.
base: baseline.yaml
name: d3vo_affine
method: {brightness: d3vo}
stages:
  - {name: stage2, objective: full, train: [depth, pose, affine], epochs: 20}

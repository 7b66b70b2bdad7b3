# Table 7 ID 3: end-to-end, "alternating": every iteration first updates OFNet with DPANet fixed,
# then DPANet with OFNet fixed, for 20 epochs.
base: af_stagewise.yaml
name: alternating
stages:
  - {name: alternating, objective: full, train: [depth, pose, af, of], update: alternating, epochs: 20}

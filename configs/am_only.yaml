# Table 5 ID 2: the appearance module without the correspondence module (AFNet on the raw
# source, no V, no L_rs, no L_ax); no OFNet, so no stage 1.
base: af_stagewise.yaml
name: am_only
method: {use_af: true, use_cm: false, use_visibility: false, use_rs: false, use_ax: false}
stages:
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 20}

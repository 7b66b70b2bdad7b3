# Table 6 ID 5: A(O) in place of the appearance module, with CM (registration + V), no L_rs, no L_ax.
base: af_stagewise.yaml
name: endosfm_cm
method: {use_af: false, use_rs: false, use_ax: false, brightness: endosfm}
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose], epochs: 20}

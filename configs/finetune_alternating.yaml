# Table 7 ID 7: stage-wise, then a third stage fine-tuning everything alternately for 12 epochs.
base: af_stagewise.yaml
name: finetune_alternating
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 20}
  - {name: stage3, objective: full, train: [depth, pose, af, of], update: alternating, epochs: 12}

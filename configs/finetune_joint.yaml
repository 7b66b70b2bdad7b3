# Table 7 ID 6: stage-wise, then a third stage fine-tuning everything jointly for 12 epochs (one
# step of the full objective for all four networks, as configs/joint.yaml). Optimiser: the
# paper's, from af_stagewise.yaml.
base: af_stagewise.yaml
name: finetune_joint
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 20}
  - {name: stage3, objective: full, train: [depth, pose, af, of], update: joint, epochs: 12}

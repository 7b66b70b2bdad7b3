# Table 7 ID 2: end-to-end, "joint": DPANet and OFNet updated together in one step of the full
# objective for 20 epochs (OFNet supervised only through it: AFNet's input and L_ax; its
# coarse heads get no gradient). The reference has no trainer for this row; the optimiser is
# the paper's (Adam (0.9, 0.99), one learning rate), from af_stagewise.yaml.
base: af_stagewise.yaml
name: joint
stages:
  - {name: joint, objective: full, train: [depth, pose, af, of], update: joint, epochs: 20}

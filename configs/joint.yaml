# Table 7 ID 2: end-to-end, "joint": DPANet and OFNet updated together in one step for 20 epochs
# (OFNet supervised through the full objective: AFNet's input and L_ax).
base: af_stagewise.yaml
name: joint
stages:
  - {name: joint, objective: full, train: [depth, pose, af, of], update: joint, epochs: 20}

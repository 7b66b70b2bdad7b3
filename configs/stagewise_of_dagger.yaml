# Table 7 ID 4: stage-wise with OFNet-dagger. Stage 1 trains OFNet together with AFNet, the
# registration term comparing the OF-registered sources with the AF-calibrated target (the
# "data fidelity loss with the appearance flow term involved") plus L_rs; stage 2 freezes OFNet
# and trains DepthNet + PoseNet + AFNet as in the default recipe (ID 5). The paper finds this
# worse than ID 5: with AF in the loss OFNet converges poorly.
base: af_stagewise.yaml
name: stagewise_of_dagger
stages:
  - {name: stage1, objective: flow, train: [of, af], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 20}

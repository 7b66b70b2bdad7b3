# Table 7 ID 7: stage-wise, then a third stage fine-tuning everything alternately for 12 epochs.
# Stage 3 alternates as configs/alternating.yaml: an OFNet step with the reference end-to-end
# trainer's OF objective (`flow_refined`: registration vs the detached refined target, masked by
# V, + edge-aware flow smoothness), the other networks frozen, then a DepthNet + PoseNet + AFNet
# step with the full objective, OFNet frozen. The optimiser stays the paper's (Adam (0.9, 0.99),
# one learning rate; the stages share optim) from af_stagewise.yaml; the reference trainer's are
#   optim.betas=[0.9,0.999] optim.network_lr={of: 1.0e-4}
base: af_stagewise.yaml
name: finetune_alternating
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 20}
  - {name: stage3, objective: full, train: [depth, pose, af, of], update: alternating, epochs: 12}

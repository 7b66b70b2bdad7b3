# Table 7 ID 3: end-to-end, "alternating", as the reference's end-to-end trainer
# (trainer_end_to_end.py), for 20 epochs. Every iteration has two optimiser steps:
#   1. OFNet alone (DepthNet, PoseNet, AFNet frozen: eval mode, no gradients) with the reference's
#      OF objective (`flow_refined`): per scale, Phi between the OF-registered source and the
#      *detached* refined target, masked by V, + losses.lambda_of (1e-3) x edge-aware smoothness of
#      the flow against the target / 2^s;
#   2. DepthNet + PoseNet + AFNet with the full objective, OFNet frozen.
# Optimiser: the reference trainer's, not the paper's -- Adam's default betas (0.9, 0.999) and a
# fixed OFNet learning rate of 1e-4 (whatever optim.lr says). For the paper's stated betas:
#   optim.betas=[0.9,0.99]
base: af_stagewise.yaml
name: alternating
optim:
  betas: [0.9, 0.999]
  network_lr: {of: 1.0e-4}
stages:
  - {name: alternating, objective: full, train: [depth, pose, af, of], update: alternating, epochs: 20}

# Stage 2 alone: OFNet frozen (taken from a stage-1 run), DepthNet + PoseNet + AFNet trained.
#   recon train --config configs/stage2.yaml init.weights=runs/stage1/final.ckpt data.train=[...]
base: af_stagewise.yaml
name: stage2
init:
  networks: [of]
stages:
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 20}

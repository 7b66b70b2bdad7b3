# Stage 1 alone: OFNet, self-supervised as the reference (per-pixel min over sources of the photometric
# error of the OF-registered source + flow smoothness, losses.lambda_of).
# Its final.ckpt feeds stage2.yaml (init.weights).
base: af_stagewise.yaml
name: stage1
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}

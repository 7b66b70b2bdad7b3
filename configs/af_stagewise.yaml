# AF-SfMLearner's default recipe (paper Sec. 4.2; Table 7 ID 5): stage-wise training.
#   stage 1: OFNet alone: per-pixel minimum over sources of the photometric error of the OF-registered
#            source (no appearance flow, no V) + flow smoothness (losses.lambda_of), as the reference
#   stage 2: OFNet frozen; DepthNet + PoseNet + AFNet jointly, with every term of Table 5 ID 6
# Adam (0.9, 0.99) as the paper states (the reference's trainers use Adam's defaults (0.9, 0.999):
# optim.betas=[0.9,0.999]), lr 1e-4 x 0.1 after 10 epochs, batch 12, 320x256, ImageNet encoders
# when available. Frozen networks are in eval mode without gradients (pipelines/train_config.py).
#
#   recon train --config configs/af_stagewise.yaml data.train=[splits/train_files.txt] --out runs/af
#
# data.train takes sequence specs (synthetic/NAME, scared/d1k1, a folder) and/or split files (*.txt).
name: af_stagewise
seed: 0
data:
  train: []
  val: []
  width: 320
  height: 256
  frame_offsets: [0, -1, 1]
  batch_size: 12
  num_workers: 2
  augment: true
  intrinsics: normalised  # the reference trains with fx = 0.82 W, fy = 1.02 H, centre (not the calibration)
nets:
  num_layers: 18
  width: 1.0
method:
  use_af: true
  use_cm: true
  use_visibility: true
  use_rs: true
  use_ax: true
  use_es: true
  brightness: none
losses:
  kappa: 1.0
  lambda_rs: 0.01
  lambda_ax: 0.01
  lambda_es: 0.0001
  lambda_of: 0.001
  ssim_alpha: 0.85
  visibility_threshold: 0.95
optim:
  lr: 1.0e-4
  network_lr: {}  # per-network initial lr, e.g. {of: 1.0e-4}
  betas: [0.9, 0.99]
  lr_step_epochs: 10
  lr_gamma: 0.1
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 20}
init:
  imagenet: optional
checkpoint:
  every_steps: 500
  per_epoch: true
log:
  every_steps: 10
  samples_every_steps: 0
device:
  device: auto
  precision: auto
  channels_last: true

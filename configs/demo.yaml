# The shipped demo model (recon/assets/demo.ckpt): the AF stage-wise recipe at CPU size --
# ResNet-18 at width 0.25 (all four networks, ~14 MB), 160x128, trained from scratch on
# synthetic endoscopy from `recon synth` (endoscope + severe lighting). Regenerate with
#   scripts/make_demo_model.sh
# which synthesises the sequences under data/synthetic/ and runs
#   recon train --config configs/demo.yaml --out runs/demo
base: af_stagewise.yaml
name: demo
seed: 0
data:
  train: [synthetic/demo-train-endoscope-11, synthetic/demo-train-severe-12, synthetic/demo-train-endoscope-13]
  val: [synthetic/demo-val-endoscope-101]
  width: 160
  height: 128
  batch_size: 4
  num_workers: 0
  val_frames: 8
nets:
  num_layers: 18
  width: 0.25
  # Synthetic motion is ~1 deg and ~2 mm per frame: with AF-SfMLearner's 0.001
  # output scale PoseNet would need raw outputs of ~17 for the rotation alone; Monodepth2's 0.01
  # keeps them O(1). Saved in the checkpoint, so `recon predict`/`run` use it automatically.
  pose_scale: 0.01
init:
  imagenet: none
optim:
  lr: 1.0e-4
  lr_step_epochs: 6
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 5}
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 12}
checkpoint:
  every_steps: 50
log:
  every_steps: 10
  samples_every_steps: 100
device:
  device: cpu
  precision: fp32
  channels_last: false
  threads: 1

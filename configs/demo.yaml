# The shipped demo model (recon/assets/demo.ckpt): the AF stage-wise recipe at CPU size --
# ResNet-18 at width 0.25 (all four networks, ~14 MB), 160x128, trained from scratch on
# synthetic endoscopy from `recon synth` (endoscope + severe lighting). Regenerate with
#   scripts/make_demo_model.sh
# which synthesises the sequences under data/synthetic/ and runs
#   recon train --config configs/demo.yaml --out runs/demo
#
# Differences from the paper's recipe, all forced by training from scratch on a 2-core CPU in
# about half an hour (the paper starts from ImageNet encoders and trains 20 + 20 epochs):
# * a warm-up stage trains DepthNet + PoseNet with the baseline objective first. From scratch,
#   OFNet learns almost no flow in a few hundred CPU steps; with an unregistered source AFNet
#   can then "calibrate" the target into the unwarped source and hide the motion, and depth and
#   pose never start to learn. Warmed-up networks already explain the motion geometrically.
# * lr 5e-4 (x0.1 after 15 epochs of a stage) instead of 1e-4 x0.1 after 10 epochs; a long
#   warm-up (20 epochs, ~2,900 steps) and short AF stages (1 + 4 epochs).
base: af_stagewise.yaml
name: demo
seed: 0
data:
  train: [synthetic/demo-train-endoscope-11, synthetic/demo-train-severe-12, synthetic/demo-train-endoscope-13,
          synthetic/demo-train-severe-14, synthetic/demo-train-endoscope-15, synthetic/demo-train-severe-16]
  val: [synthetic/demo-val-endoscope-101]
  width: 160
  height: 128
  batch_size: 4
  num_workers: 0
  val_frames: 8
  intrinsics: calibration  # synthetic sequences carry their exact K (here equal to the normalised one)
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
  lr: 5.0e-4
  lr_step_epochs: 15
stages:
  - name: warmup
    objective: full
    train: [depth, pose]
    epochs: 20
    method: {use_af: false, use_cm: false, use_visibility: false, use_rs: false, use_ax: false}
  - {name: stage1, objective: flow, train: [of], epochs: 1}
  - {name: stage2, objective: full, train: [depth, pose, af], epochs: 4}
checkpoint:
  every_steps: 50
log:
  every_steps: 10
  samples_every_steps: 200
device:
  device: cpu
  precision: fp32
  channels_last: false
  threads: 1
  compile_losses: true  # ~1.5x faster steps here (bf16 buys little at width 0.25)

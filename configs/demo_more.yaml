# Stage B of the shipped demo model (scripts/make_demo_model.sh): the stage-A model (configs/demo.yaml:
# synthetic abdomen only, no scope border) fine-tuned on both synthetic scenes (abdomen and colon),
# three lightings (endoscope, severe, wet) and half the sequences seen through a scope's circular
# field of view (recon synth --fov circle), found from the frames themselves (data.mask: auto) and
# kept out of every loss term. Seeds 21-32: never used by the held-out evaluations (101/102,
# 201/202). The stage-A weights come from init.weights (the script passes stage A's final.ckpt).
base: demo.yaml
name: demo_more
data:
  train: [synthetic/demo-more-abdomen-endoscope-21, synthetic/demo-more-abdomen-endoscope-fov-22,
          synthetic/demo-more-abdomen-severe-23, synthetic/demo-more-abdomen-severe-fov-24,
          synthetic/demo-more-abdomen-wet-25, synthetic/demo-more-abdomen-wet-fov-26,
          synthetic/demo-more-colon-endoscope-27, synthetic/demo-more-colon-endoscope-fov-28,
          synthetic/demo-more-colon-severe-29, synthetic/demo-more-colon-severe-fov-30,
          synthetic/demo-more-colon-wet-31, synthetic/demo-more-colon-wet-fov-32]
  val: [synthetic/demo-val-severe-102]
  mask: auto
init:
  imagenet: none
  weights: recon/assets/demo.ckpt
optim:
  lr: 2.0e-4
  lr_step_epochs: 3
stages:
  - {name: more, objective: full, train: [depth, pose, af], epochs: 4}

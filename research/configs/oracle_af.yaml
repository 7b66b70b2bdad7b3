# Oracle AF: the full model (full.yaml: AM + CM + L_ax, stage-wise) with AFNet's output C replaced by
# the ground-truth brightness change, C = -(exposure + specular + shading) of the pair's GT
# intermediates (noise-free; 0 where the source does not see the target pixel). It is the upper
# bound of what brightness calibration can buy on the synthetic benchmark: if this row does not
# beat the baseline under `severe`, no AFNet can, and the benchmark cannot show the paper's claim.
# Everything else is as in full: OFNet registers the source for L_ax and gives V, which multiplies
# C as it does AFNet's; the same C serves every scale. AFNet is neither built nor trained, and L_rs
# (which only regularises AFNet) is off. Needs training sequences written with
#   recon synth --intermediates --out data/synthetic/NAME ...
# Ground truth at training time: an experiment, never a model to ship.
base: ../../configs/full.yaml
plugins: [research.oracles]  # registers method.appearance / method.motion "oracle"
name: oracle_af
method:
  appearance: oracle
  use_rs: false
stages:
  - {name: stage1, objective: flow, train: [of], epochs: 20}
  - {name: stage2, objective: full, train: [depth, pose], epochs: 20}

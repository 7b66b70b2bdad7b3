# Table 6 ID 3: baseline + Endo-SfMLearner's brightness transformer A(O), read as its analytic
# alignment: each channel of the warped source is matched to the target's per-image mean and
# standard deviation (no learned parameters).
base: baseline.yaml
name: endosfm_affine
method: {brightness: endosfm}

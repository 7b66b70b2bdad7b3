# Oracle AF without OFNet's visibility mask (V = 1): the GT brightness change calibrates the target
# where the GT sees the pixel from the source (0 elsewhere), and the data term is not masked. With
# oracle_af it separates what the calibration buys from what the learned V costs (oracle_af is
# worse than the baseline under `endoscope`; OFNet's V agrees with GT visibility at IoU ~0.7).
base: oracle_af.yaml
plugins: [research.oracles]  # registers method.appearance / method.motion "oracle"
name: oracle_af_no_v
method: {use_visibility: false}

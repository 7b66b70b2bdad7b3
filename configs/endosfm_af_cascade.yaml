# Table 6 ID 8: cascade A(O) -> AF: mean/std alignment first, then AFNet on the aligned registration.
base: af_stagewise.yaml
name: endosfm_af_cascade
method: {brightness: endosfm}

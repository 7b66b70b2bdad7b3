# Table 5 ID 8: the full method without the visibility mask V (V = 1 everywhere).
base: af_stagewise.yaml
name: no_visibility
method: {use_visibility: false}

# Table 5 ID 7: the full method without the edge-aware disparity smoothness L_es.
base: af_stagewise.yaml
name: no_es
method: {use_es: false}

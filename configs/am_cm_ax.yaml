# Table 5 ID 5: AM + CM + L_ax.
base: af_stagewise.yaml
name: am_cm_ax
method: {use_rs: false, use_ax: true}

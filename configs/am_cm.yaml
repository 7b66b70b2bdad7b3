# Table 5 ID 3: AM + CM (registration + V), no L_rs, no L_ax.
base: af_stagewise.yaml
name: am_cm
method: {use_rs: false, use_ax: false}

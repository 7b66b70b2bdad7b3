# Table 5 ID 4: AM + CM + L_rs.
base: af_stagewise.yaml
name: am_cm_rs
method: {use_rs: true, use_ax: false}

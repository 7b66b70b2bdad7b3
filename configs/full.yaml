# Table 5 / Table 6 ID 6: AM + CM + L_rs + L_ax (+ L_es, V) -- the default recipe itself.
base: af_stagewise.yaml
name: full

"""Research on top of recon (not installed): the ablation experiment, oracles, diagnostics. See README.md."""

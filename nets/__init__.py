"""Networks of AF-SfMLearner. Plain nn.Modules: no files, no CLI, no state between calls."""

"""`pmbench`: how fast the twins run, on which machine: the benchmark inputs (batches),
timing, the upstream anchors and goals, the bench report and CLI runner, the deployment
latency, the CPU's instruction sets, glibc malloc settings, the preprocessing and loader
benches (`pmcore bench preprocess`, `pmcore bench loader`).

Framework-free (NumPy and pmcore only); pmjax.bench and pmtorch.bench are the twins' entry
points. Nothing is imported here, so `pmbench.args` loads without NumPy (a fast `--help`).
"""

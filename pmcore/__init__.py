"""pmcore: the framework-free core of PanguMotion (config, data, batching, metrics, plots).

Imports neither JAX nor torch.
"""

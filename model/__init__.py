"""regiontx model: features, networks, growth, baselines, metrics, I/O, datasets.

Self-contained: imports nothing from service/ or worker/. Modules that need torch import it
themselves; importing `model` or `model.io` does not.
"""

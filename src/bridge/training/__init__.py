"""Training: the three BRIDGE stages and the baselines (``stages``), the trainer (``trainer``, ``ema``),
kNN pseudo-labels for the router (``knn``) and the configuration (``config``).  See docs/training.md."""

"""model.baselines.classic: see docs/ARCHITECTURE.md."""

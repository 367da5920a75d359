"""model.training: see docs/ARCHITECTURE.md."""

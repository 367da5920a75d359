"""model.eval: see docs/ARCHITECTURE.md."""

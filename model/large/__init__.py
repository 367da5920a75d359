"""model.large: see docs/ARCHITECTURE.md."""

"""model.data: see docs/ARCHITECTURE.md."""

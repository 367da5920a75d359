"""model.cli: see docs/ARCHITECTURE.md."""

"""model.nn: see docs/ARCHITECTURE.md."""

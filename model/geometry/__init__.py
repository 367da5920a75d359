"""model.geometry: see docs/ARCHITECTURE.md."""

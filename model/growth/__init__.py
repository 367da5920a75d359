"""model.growth: see docs/ARCHITECTURE.md."""

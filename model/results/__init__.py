"""model.results: see docs/ARCHITECTURE.md."""

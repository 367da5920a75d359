"""regiontx HTTP front end (FastAPI). Never imports torch."""

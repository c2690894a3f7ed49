"""The REST API (FastAPI) over the service's read side."""

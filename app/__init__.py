"""The station's web face: FastAPI pages for operators, engineers and admins (and /api/v1)."""

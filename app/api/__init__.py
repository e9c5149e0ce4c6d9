"""/api/v1: the versioned, token-protected JSON API for the MES.

`build_api_router(db)` returns the router that `app.main.create_app` mounts at /api/v1.
"""

from app.api.routes import build_api_router

__all__ = ["build_api_router"]

"""/api/v1: the versioned, token-protected JSON API for the MES.

`station_api_router(db)` returns the router that `app.main.create_app` mounts at /api/v1;
`build_api_router(history, check_token)` the same endpoints over any history
(station.history), which the fleet server mounts with its own.
"""

from app.api.routes import build_api_router, station_api_router

__all__ = ["build_api_router", "station_api_router"]

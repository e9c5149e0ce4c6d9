"""Conditional GET of a run record: one rule for the station's and the fleet's API."""

from __future__ import annotations

from typing import Any

from fastapi import Response


def record_response(record: dict[str, Any], etag: str, if_none_match: str | None,
                    response: Response) -> Any:
    """304 when `If-None-Match` names `etag` (weak or strong, or `*`), else the record with
    its `ETag` header set on `response`."""
    if if_none_match is not None:
        tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
        if etag in tags or "*" in tags:
            return Response(status_code=304, headers={"ETag": etag})
    response.headers["ETag"] = etag
    return record

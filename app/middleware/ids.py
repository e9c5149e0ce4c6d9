"""Integers from paths, queries and forms, range-checked at the boundary.

SQLite stores signed 64-bit integers; a larger Python int makes every query that binds it
raise OverflowError (a 500). Every id a route takes is one of these types, so a number out
of range is refused as invalid input (a 404 for a path, a 422 for a query or form field,
app/middleware/errors.py) before any query runs. tests/test_security.py checks that every route's
integers are bounded, so a new page cannot forget.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Form, Path, Query
from pydantic import Field

INT64_MAX = 2**63 - 1

#: A row id (or attempt number) in a path: 1 ... 2**63 - 1.
PathId = Annotated[int, Path(ge=1, le=INT64_MAX)]
#: A row id in a form field.
FormId = Annotated[int, Form(ge=1, le=INT64_MAX)]
#: An optional row id in the query string.
QueryId = Annotated[int | None, Query(ge=1, le=INT64_MAX)]
#: Row ids given as a repeated query parameter (`?run=1&run=2`).
QueryIds = Annotated[list[Annotated[int, Field(ge=1, le=INT64_MAX)]], Query()]

"""Jinja2 rendering: pages and their `_partial.html` swap targets.

A page template includes its partials; a request made by htmx (`HX-Request`) gets only the
partial, so the same fragment serves the first page load and every later swap.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any
from urllib.parse import quote

from fastapi import Request
from fastapi.responses import HTMLResponse
from jinja2 import Environment, FileSystemLoader, StrictUndefined, select_autoescape
from markupsafe import Markup

from app.presenters.coefficients import group_title, verdict_label


def fmt_num(value: Any, digits: int = 4) -> str:
    """A number for tables: `digits` significant figures, "-" for none, "NaN" shown as is."""
    if value is None:
        return "-"
    x = float(value)
    if math.isnan(x) or math.isinf(x):
        return str(x)
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def fmt_time(value: str | None) -> str:
    """`2026-12-13T19:03:15.123Z` -> `2026-12-13 19:03:15` (UTC, as stored)."""
    if not value:
        return "-"
    return value.replace("T", " ")[:19]


def fixed(value: Any, digits: int = 0) -> str:
    """A number with a fixed count of decimals (rates, angles on the operator panel)."""
    if value is None:
        return "-"
    return f"{float(value):.{digits}f}"


def path_segment(value: Any) -> str:
    """A value as one URL path segment (a serial number in /units/{serial})."""
    return quote(str(value), safe="")


#: Display units as printed: the stored tables say ppm, urad, ug.
UNIT_LABELS = {"urad": "µrad", "ug": "µg", "m/s^2": "m/s²", "1": ""}


def unit_label(value: Any) -> str:
    return UNIT_LABELS.get(str(value), str(value))


def to_json(value: Any) -> Markup:
    """JSON safe to embed in a <script type="application/json"> element."""
    text = json.dumps(value, separators=(",", ":"), allow_nan=False)
    return Markup(text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026"))


class Templates:
    def __init__(self, directory: Path, globals_: dict[str, Any] | None = None) -> None:
        self.env = Environment(
            loader=FileSystemLoader(str(directory)),
            autoescape=select_autoescape(["html"]),
            undefined=StrictUndefined,
            trim_blocks=True,
            lstrip_blocks=True,
        )
        self.env.filters["num"] = fmt_num
        self.env.filters["time"] = fmt_time
        self.env.filters["tojson_script"] = to_json
        self.env.filters["fixed"] = fixed
        self.env.filters["pathseg"] = path_segment
        self.env.filters["unit"] = unit_label
        self.env.filters["verdict_label"] = verdict_label
        self.env.filters["group_title"] = group_title
        self.env.globals.update({"fleet": False, **(globals_ or {})})

    def render_string(
        self, request: Request, name: str, context: dict[str, Any] | None = None
    ) -> str:
        ctx: dict[str, Any] = {
            "request": request,
            "user": getattr(request.state, "user", None),
            "csrf_token": getattr(request.state, "csrf_token", ""),
        }
        ctx.update(context or {})
        return self.env.get_template(name).render(ctx)

    def render(
        self,
        request: Request,
        name: str,
        context: dict[str, Any] | None = None,
        *,
        status_code: int = 200,
        headers: dict[str, str] | None = None,
    ) -> HTMLResponse:
        html = self.render_string(request, name, context)
        return HTMLResponse(html, status_code=status_code, headers=headers)

    def page(
        self,
        request: Request,
        page: str,
        partial: str,
        context: dict[str, Any] | None = None,
        **kw: Any,
    ) -> HTMLResponse:
        """The full `page`, or only `partial` when htmx asks (HX-Request header)."""
        is_htmx = request.headers.get("HX-Request") == "true"
        # Boosted navigations want the whole page even though they come from htmx.
        if is_htmx and request.headers.get("HX-Boosted") != "true":
            return self.render(request, partial, context, **kw)
        return self.render(request, page, context, **kw)

"""The Content-Disposition header of a download, safe for any stored value in its name.

A file name is built from stored values (a unit's serial number, a run id). New serials
keep the rule of station/serials.py, but runs stored before it may hold any text: quotes,
`;`, CR LF, non-ASCII letters. `attachment(name)` gives the header of RFC 6266: an ASCII
`filename` with everything but letters, digits, `.`, `_`, `+` and `-` replaced by `_` (so
no value can end the quoted string, add a parameter or a header line), and, when that
changed the name, the exact name as `filename*=UTF-8''...` (RFC 5987 percent-encoding),
which browsers prefer.
"""

from __future__ import annotations

import re
from urllib.parse import quote

_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")


def ascii_filename(name: str) -> str:
    """`name` with every character outside [A-Za-z0-9._+-] replaced by `_`."""
    return _UNSAFE.sub("_", name) or "download"


def attachment(name: str) -> dict[str, str]:
    """The Content-Disposition header that offers the response as a file named `name`."""
    fallback = ascii_filename(name)
    value = f'attachment; filename="{fallback}"'
    if fallback != name:
        value += f"; filename*=UTF-8''{quote(name, safe='')}"
    return {"Content-Disposition": value}

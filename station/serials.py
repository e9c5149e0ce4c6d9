"""The one rule for a unit's serial number, checked wherever a serial enters.

The operator panel, `srt-station calibrate --serial` and `simulate --serial`, the API's
`serial` filter and path, and the fleet's ingest of a pushed record all ask
`serial_problem` and refuse what it names. A serial is what barcode labels carry:
capitals, digits and dashes, 3 to 32 long, so it is safe as it stands in a file name, a
URL path segment, an HTTP header and a log line. Runs stored before the rule may hold
other values; every reader copes with them (app/middleware/downloads.py for file names).
"""

from __future__ import annotations

import re

#: A serial number as barcode labels carry it: capitals, digits and dashes, 3 to 32 long.
SERIAL_PATTERN = r"[A-Z0-9][A-Z0-9-]{2,31}"
_SERIAL = re.compile(SERIAL_PATTERN)
#: The rule in words, for messages.
SERIAL_RULE = ("3 to 32 capital letters, digits and dashes, starting with a letter or digit, "
               "e.g. SN-0001")
_SHOWN_MAX = 40


def shown(serial: str) -> str:
    """`serial` as a message may quote it: control characters escaped, long ones cut."""
    text = serial if serial.isprintable() else serial.encode("unicode_escape").decode("ascii")
    return text if len(text) <= _SHOWN_MAX else text[:_SHOWN_MAX] + "…"


def serial_problem(serial: str) -> str | None:
    """None when `serial` is a well-formed serial number, else what is wrong with it."""
    if not serial:
        return "the serial number is empty: scan or type the unit's serial number"
    if _SERIAL.fullmatch(serial) is None:
        return f"“{shown(serial)}” is not a valid serial number: use {SERIAL_RULE}."
    return None

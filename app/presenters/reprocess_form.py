"""The re-process form's fields, checked before any work is done.

The form's types only say "an integer", "a number above 0"; `inf` and `1e400` are numbers
above 0 too, and used to run the whole processing before failing on the audit entry.
"""

from __future__ import annotations

import math

from app.middleware.errors import Unprocessable

MAX_ITERATIONS = 20
#: ppm / micro-radian / micro-g: a larger tolerance would stop after the first pass.
MAX_TOLERANCE = 1000.0


def check_reprocess_options(iterations: int | None, tolerance: float | None) -> None:
    """Raise `Unprocessable` (422) naming the field unless both are usable (None: the
    field was left blank, the run's profile decides)."""
    if iterations is not None and not 1 <= iterations <= MAX_ITERATIONS:
        raise Unprocessable(
            f"Max. iterations must be a whole number from 1 to {MAX_ITERATIONS}, "
            f"got {iterations}.")
    if tolerance is not None and (not math.isfinite(tolerance)
                                  or not 0 < tolerance <= MAX_TOLERANCE):
        raise Unprocessable(
            f"Tolerance must be a number above 0 and at most {MAX_TOLERANCE:g} "
            f"(ppm, urad, ug), got {tolerance}.")

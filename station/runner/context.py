"""The frozen context of one run: who, what, where, with which settings.

It exists from `CalibrationRun.prepare()` on (a new run's row is created, or an
interrupted run is loaded to resume), so nothing after that handles a half-known run.
`processing_options` is the one translation of a profile into the computation's
settings, used by the runner and by re-processing alike.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import cast

from station.config import Profile
from station.srt.earth import Site
from station.srt.measurements import Averaging, MeasureOptions
from station.srt.measurements import GyroBiasMode as GyroBias
from station.srt.pipeline import ProcessingOptions


def processing_options(profile: Profile, *, max_iterations: int | None = None,
                       tolerance: float | None = None) -> ProcessingOptions:
    """The computation's settings from the profile's `[windows]` and `[processing]`
    (docs/formats.md); an engineer's re-processing may override iterations and tolerance."""
    pr = profile.processing
    options = ProcessingOptions(
        measure=MeasureOptions(averaging=cast(Averaging, profile.averaging),
                               gyro_bias=cast(GyroBias, pr.gyro_bias)),
        max_iterations=profile.iterations, g_sensitivity=pr.g_sensitivity,
        held_prior_sigma=dict(pr.held_prior_sigma), birge=pr.birge)
    if max_iterations is not None:
        options = replace(options, max_iterations=max_iterations)
    if tolerance is not None:
        options = replace(options, tolerance=tolerance)
    return options


@dataclass(frozen=True)
class RunContext:
    """What a run is, fixed once it is prepared. Times in s on the IMU sample clock."""

    run_id: int
    serial: str
    operator: str
    profile: Profile
    site: Site
    sample_rate_hz: float
    resumed: bool

    def samples(self, seconds: float) -> int:
        """`seconds` of IMU data as a number of samples (at least one)."""
        return max(1, round(seconds * self.sample_rate_hz))

    @property
    def options(self) -> ProcessingOptions:
        return processing_options(self.profile)

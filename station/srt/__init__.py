"""The SRT mathematics (SRT-MATH.md): pure functions on arrays, no I/O.

    from station.srt import SEQUENCES, predict
    m = predict(SEQUENCES["7"], errors={"kxx": 1e-4, "nxy": 2e-5}, g=9.80665)
"""

from station.srt.compensation import CoefficientSet, TriadCoefficients
from station.srt.earth import Site, normal_gravity
from station.srt.gyro_bias import SequenceTiming, gyro_bias_effect
from station.srt.model import Measurement, observability, predict, sensitivity
from station.srt.observability import Observability, structural
from station.srt.params import PARAM_NAMES
from station.srt.pipeline import (
    ProcessingOptions,
    ProcessResult,
    SequenceData,
    measure_sequence,
    process,
)
from station.srt.sequences import SEQUENCES, TABLE1_ORDER, Rotation, Sequence, SequenceError

__all__ = [
    "PARAM_NAMES",
    "SEQUENCES",
    "TABLE1_ORDER",
    "CoefficientSet",
    "Measurement",
    "Observability",
    "ProcessResult",
    "ProcessingOptions",
    "Rotation",
    "Sequence",
    "SequenceData",
    "SequenceError",
    "SequenceTiming",
    "Site",
    "TriadCoefficients",
    "gyro_bias_effect",
    "measure_sequence",
    "normal_gravity",
    "observability",
    "predict",
    "process",
    "sensitivity",
    "structural",
]

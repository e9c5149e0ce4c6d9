"""The SRT mathematics (docs/srt-math.md): pure functions on arrays, no I/O.

    from station.srt import SEQUENCES, predict
    m = predict(SEQUENCES["7"], errors={"kxx": 1e-4, "nxy": 2e-5}, g=9.80665)
"""

from station.lazy import lazy_exports

# Imported on first use: `import station.srt.sequences` need not load the pipeline.
__getattr__, __dir__ = lazy_exports(__name__, {
    "station.srt.compensation": ("CoefficientSet", "TriadCoefficients"),
    "station.srt.earth": ("Site", "normal_gravity"),
    "station.srt.gyro_bias": ("SequenceTiming", "gyro_bias_effect"),
    "station.srt.model": ("Measurement", "predict", "sensitivity"),
    "station.srt.observability": ("Observability", "structural"),
    "station.srt.params": ("PARAM_NAMES",),
    "station.srt.pipeline": ("ProcessingOptions", "ProcessResult", "SequenceData",
                             "measure_sequence", "process"),
    "station.srt.sequences": ("SEQUENCES", "TABLE1_ORDER", "Rotation", "Sequence",
                              "SequenceError"),
})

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
    "predict",
    "process",
    "sensitivity",
    "structural",
]

"""Recording file format, version 1: load, validate and save (docs/formats.md section 1).

A recording is a NumPy `.npz` archive with a JSON `meta` string and three arrays per
sequence (`K_t`, `K_dtheta`, `K_dv`). Loading validates everything processing relies on
and raises `RecordingError` with one line naming the file, sequence and field at fault.
Fields this version does not know are kept in `meta_extra` / `extra` and written back on
save, so newer files survive a round trip through older code.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from station.srt.earth import Site
from station.srt.sequences import Sequence, SequenceError

__all__ = [
    "FORMAT",
    "MIN_WINDOW_S",
    "MIN_WINDOW_SAMPLES",
    "SUPPORTED_VERSIONS",
    "VERSION",
    "Recording",
    "RecordingError",
    "SequenceRecord",
    "Site",
    "load_recording",
    "recording_from_bytes",
    "recording_to_bytes",
    "save_recording",
]

FORMAT = "srt-recording"
VERSION = 1
SUPPORTED_VERSIONS = (1,)

#: A stationary averaging window must hold at least this many samples ...
MIN_WINDOW_SAMPLES = 10
#: ... and last at least this long, seconds.
MIN_WINDOW_S = 0.1

_SITE_FIELDS = ("latitude_deg", "height_m", "fixture_heading_deg", "gravity_mps2")
_IMU_FIELDS = ("sample_rate_hz", "serial")
_SEQ_FIELDS = (
    "key", "id", "inner_deg", "outer_deg", "rotations", "rate_dps",
    "start_window_s", "end_window_s",
)  # fmt: skip
_TOP_FIELDS = ("format", "version", "site", "imu", "sequences")
_ARRAY_SUFFIXES = ("_t", "_dtheta", "_dv")


class RecordingError(ValueError):
    """A recording file is malformed; the message is one line naming the problem."""


@dataclass(frozen=True)
class SequenceRecord:
    """The raw data of one sequence of a run.

    t : (N,) float64, s, time at the END of each increment; increment k covers (t[k-1], t[k]].
    dtheta : (N, 3) float64, rad, gyro angle increments in the IMU frame B.
    dv : (N, 3) float64, m/s, accelerometer velocity increments in B.
    """

    key: str
    spec: Sequence
    rate_dps: float
    start_window_s: tuple[float, float]
    end_window_s: tuple[float, float]
    t: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Recording:
    """One SRT run of one unit: site, IMU, and the sequences' raw increments."""

    site: Site
    sample_rate_hz: float
    serial: str
    sequences: tuple[SequenceRecord, ...]
    # Unknown fields, kept as they came: top-level keys directly, unknown "site" and "imu"
    # fields under meta_extra["site"] / meta_extra["imu"].
    meta_extra: dict[str, Any] = field(default_factory=dict)

    def sequence(self, key: str) -> SequenceRecord:
        for s in self.sequences:
            if s.key == key:
                return s
        raise KeyError(f"recording has no sequence with key {key!r}")


# -- saving -------------------------------------------------------------------------------


def _meta_dict(rec: Recording) -> dict[str, Any]:
    extra = dict(rec.meta_extra)
    site_extra = dict(extra.pop("site", {}) or {})
    imu_extra = dict(extra.pop("imu", {}) or {})
    site: dict[str, Any] = {**rec.site.as_dict(), **site_extra}
    imu: dict[str, Any] = {"sample_rate_hz": float(rec.sample_rate_hz), "serial": rec.serial}
    imu.update(imu_extra)
    seqs = []
    for s in rec.sequences:
        d: dict[str, Any] = {"key": s.key}
        d.update(s.spec.as_dict())
        d["rate_dps"] = float(s.rate_dps)
        d["start_window_s"] = [float(v) for v in s.start_window_s]
        d["end_window_s"] = [float(v) for v in s.end_window_s]
        d.update(s.extra)
        seqs.append(d)
    meta: dict[str, Any] = {"format": FORMAT, "version": VERSION, "site": site, "imu": imu}
    meta["sequences"] = seqs
    meta.update(extra)
    return meta


def _write(target: Any, rec: Recording) -> None:
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(_meta_dict(rec)))}
    for s in rec.sequences:
        arrays[f"{s.key}_t"] = np.asarray(s.t, dtype=np.float64)
        arrays[f"{s.key}_dtheta"] = np.asarray(s.dtheta, dtype=np.float64)
        arrays[f"{s.key}_dv"] = np.asarray(s.dv, dtype=np.float64)
    np.savez_compressed(target, **arrays)


def save_recording(path: str | Path, rec: Recording) -> None:
    """Write `rec` to `path` (np.savez_compressed; the name is used exactly as given).

    Deterministic: numpy writes each entry with a fixed zip time stamp (1980-01-01) and the
    meta JSON keeps its key order, so the same recording always gives the same bytes; the
    fleet relies on it (a download must match the sha256 the station pushed), and
    tests/test_recording_format.py holds numpy to it."""
    with open(path, "wb") as f:
        _write(f, rec)


def recording_to_bytes(rec: Recording) -> bytes:
    """The `.npz` file content of `rec`."""
    buf = io.BytesIO()
    _write(buf, rec)
    return buf.getvalue()


# -- loading ------------------------------------------------------------------------------


def load_recording(path: str | Path) -> Recording:
    """Read and validate a recording file; raises RecordingError (one line) if malformed."""
    p = Path(path)
    try:
        f = p.open("rb")
    except OSError as e:
        raise RecordingError(f"{p}: cannot read: {e.strerror or e}") from None
    with f:  # the arrays are inflated from the file itself, not from a copy of it in memory
        return _parse(f, str(p))


def recording_from_bytes(b: bytes, name: str = "recording") -> Recording:
    """Parse and validate `.npz` content; `name` is used in error messages."""
    return _parse(io.BytesIO(b), name)


def _parse(fp: BinaryIO, name: str) -> Recording:
    if not zipfile.is_zipfile(fp):
        raise RecordingError(f"{name}: not a recording (.npz zip archive expected)")
    fp.seek(0)
    try:
        npz = np.load(fp, allow_pickle=False)
    except Exception as e:  # a damaged archive shows up as many different exceptions
        raise RecordingError(f"{name}: damaged .npz archive: {_one_line(e)}") from None
    with npz:
        files = set(npz.files)
        if "meta" not in files:
            raise RecordingError(f"{name}: no 'meta' entry: not an SRT recording")
        meta = _load_meta(npz, name)
        site, site_extra = _parse_site(meta["site"], name)
        rate, serial, imu_extra = _parse_imu(meta["imu"], name)
        # Inflating the arrays is most of the cost of loading; zlib releases the GIL while
        # it works, so the arrays are read on all cores while the sequences are checked in
        # order (an error names the first fault in file order, as a serial read would).
        pool = ThreadPoolExecutor(max(1, min(8, os.cpu_count() or 1)))
        try:
            arrays = {k: pool.submit(_read_array, npz, k, name)
                      for k in sorted(files) if k.endswith(_ARRAY_SUFFIXES)}
            seqs = _parse_sequences(meta["sequences"], arrays, rate, name)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    extra = {k: v for k, v in meta.items() if k not in _TOP_FIELDS}
    if site_extra:
        extra["site"] = site_extra
    if imu_extra:
        extra["imu"] = imu_extra
    return Recording(site, rate, serial, seqs, extra)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _read_array(npz: Any, key: str, name: str) -> np.ndarray:
    try:
        return npz[key]
    except ValueError as e:  # object arrays need pickle, which is refused
        raise RecordingError(f"{name}: array '{key}' cannot be read: {_one_line(e)}") from None
    except Exception as e:
        raise RecordingError(f"{name}: array '{key}' is damaged: {_one_line(e)}") from None


def _load_meta(npz: Any, name: str) -> dict[str, Any]:
    raw = _read_array(npz, "meta", name)
    if raw.shape != () or raw.dtype.kind not in "US":
        raise RecordingError(f"{name}: 'meta' must be a 0-d string array holding JSON")
    text = raw.item()
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise RecordingError(f"{name}: 'meta' is not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{name}: 'meta' must be a JSON object")
    if meta.get("format") != FORMAT:
        raise RecordingError(
            f"{name}: meta.format is {meta.get('format')!r}, expected {FORMAT!r}"
        )
    version = meta.get("version")
    if version not in SUPPORTED_VERSIONS or isinstance(version, bool):
        supported = ", ".join(str(v) for v in SUPPORTED_VERSIONS)
        raise RecordingError(
            f"{name}: recording version {version!r} is not supported (supported: {supported})"
        )
    for key in ("site", "imu", "sequences"):
        if key not in meta:
            raise RecordingError(f"{name}: meta has no '{key}' field")
    for key in ("site", "imu"):
        if not isinstance(meta[key], dict):
            raise RecordingError(f"{name}: meta.{key} must be a JSON object")
    if not isinstance(meta["sequences"], list) or not meta["sequences"]:
        raise RecordingError(f"{name}: meta.sequences must be a non-empty list")
    return meta


def _number(value: Any, where: str, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RecordingError(f"{name}: {where} must be a number, got {value!r}")
    v = float(value)
    if not np.isfinite(v):
        raise RecordingError(f"{name}: {where} must be finite, got {value!r}")
    return v


def _parse_site(d: dict[str, Any], name: str) -> tuple[Site, dict[str, Any]]:
    # Earth rate needs latitude and heading; gravity needs height unless it was surveyed.
    required = ["latitude_deg", "fixture_heading_deg"]
    if d.get("gravity_mps2") is None:
        required.append("height_m")
    for f in required:
        if f not in d:
            why = " (needed for normal gravity without gravity_mps2)" if f == "height_m" else ""
            raise RecordingError(f"{name}: meta.site has no '{f}' field{why}")
    lat = _number(d["latitude_deg"], "site.latitude_deg", name)
    if not -90.0 <= lat <= 90.0:
        raise RecordingError(f"{name}: site.latitude_deg {lat} is outside -90..90")
    height = _number(d.get("height_m", 0.0), "site.height_m", name)
    heading = _number(d["fixture_heading_deg"], "site.fixture_heading_deg", name)
    grav = d.get("gravity_mps2")
    if grav is not None:
        grav = _number(grav, "site.gravity_mps2", name)
        if not 9.7 <= grav <= 9.9:
            raise RecordingError(f"{name}: site.gravity_mps2 {grav} is not an earth gravity")
    extra = {k: v for k, v in d.items() if k not in _SITE_FIELDS}
    return Site(lat, height, heading, grav), extra


def _parse_imu(d: dict[str, Any], name: str) -> tuple[float, str, dict[str, Any]]:
    if "sample_rate_hz" not in d:
        raise RecordingError(f"{name}: meta.imu has no 'sample_rate_hz' field")
    rate = _number(d["sample_rate_hz"], "imu.sample_rate_hz", name)
    if rate <= 0:
        raise RecordingError(f"{name}: imu.sample_rate_hz must be positive, got {rate}")
    serial = d.get("serial", "")
    if not isinstance(serial, str):
        raise RecordingError(f"{name}: imu.serial must be a string, got {serial!r}")
    extra = {k: v for k, v in d.items() if k not in _IMU_FIELDS}
    return rate, serial, extra


def _window(value: Any, where: str, name: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise RecordingError(f"{name}: {where} must be [start, end] in seconds, got {value!r}")
    a = _number(value[0], where, name)
    b = _number(value[1], where, name)
    if b <= a:
        raise RecordingError(f"{name}: {where} {[a, b]} is inverted or empty (end <= start)")
    return a, b


def _parse_sequences(
    items: list[Any], arrays: Mapping[str, Future[np.ndarray]], rate: float, name: str
) -> tuple[SequenceRecord, ...]:
    out: list[SequenceRecord] = []
    seen: set[str] = set()
    for i, d in enumerate(items):
        if not isinstance(d, dict):
            raise RecordingError(f"{name}: meta.sequences[{i}] must be a JSON object")
        key = d.get("key")
        if not isinstance(key, str) or not key:
            raise RecordingError(f"{name}: meta.sequences[{i}] has no 'key' (a non-empty string)")
        if key in seen:
            raise RecordingError(f"{name}: duplicate sequence key {key!r}")
        seen.add(key)
        out.append(_parse_sequence(d, key, arrays, rate, name))
    return tuple(out)


def _parse_sequence(
    d: dict[str, Any], key: str, arrays_in: Mapping[str, Future[np.ndarray]], rate: float,
    name: str,
) -> SequenceRecord:
    where = f"sequence {key!r}"
    for f in ("id", "inner_deg", "outer_deg", "rotations", "rate_dps",
              "start_window_s", "end_window_s"):  # fmt: skip
        if f not in d:
            raise RecordingError(f"{name}: {where} has no '{f}' field")
    try:
        spec_in = {f: d[f] for f in ("inner_deg", "outer_deg", "rotations")}
        spec = Sequence.from_dict({"id": str(d["id"]), **spec_in})
    except SequenceError as e:
        raise RecordingError(f"{name}: {where}: {_one_line(e)}") from None
    rate_dps = _number(d["rate_dps"], f"{where} rate_dps", name)
    if rate_dps <= 0:
        raise RecordingError(f"{name}: {where} rate_dps must be positive, got {rate_dps}")
    sw = _window(d["start_window_s"], f"{where} start_window_s", name)
    ew = _window(d["end_window_s"], f"{where} end_window_s", name)

    arrays = {}
    for suffix, ncol in (("t", 0), ("dtheta", 3), ("dv", 3)):
        k = f"{key}_{suffix}"
        if k not in arrays_in:
            raise RecordingError(f"{name}: {where} has no array '{k}'")
        a = arrays_in[k].result()
        if a.dtype != np.float64:
            raise RecordingError(f"{name}: array '{k}' has dtype {a.dtype}, expected float64")
        want = "(N,)" if ncol == 0 else "(N, 3)"
        ok = a.ndim == 1 if ncol == 0 else (a.ndim == 2 and a.shape[1] == 3)
        if not ok:
            raise RecordingError(f"{name}: array '{k}' has shape {a.shape}, expected {want}")
        if not np.isfinite(a).all():
            bad = int(np.count_nonzero(~np.isfinite(a)))
            raise RecordingError(f"{name}: array '{k}' holds {bad} NaN or infinite value(s)")
        arrays[suffix] = a
    t, dtheta, dv = arrays["t"], arrays["dtheta"], arrays["dv"]
    if not (len(t) == len(dtheta) == len(dv)):
        raise RecordingError(
            f"{name}: {where} arrays differ in length: t {len(t)}, dtheta {len(dtheta)}, "
            f"dv {len(dv)}"
        )
    if len(t) < 2:
        raise RecordingError(f"{name}: {where} holds {len(t)} sample(s), too few to process")
    steps = np.diff(t)
    if not (steps > 0).all():
        k = int(np.argmax(steps <= 0)) + 1
        raise RecordingError(
            f"{name}: array '{key}_t' is not strictly increasing (at sample {k}: "
            f"{t[k - 1]!r} then {t[k]!r})"
        )
    _check_windows(t, sw, ew, rate, where, name)
    extra = {k: v for k, v in d.items() if k not in _SEQ_FIELDS}
    return SequenceRecord(key, spec, rate_dps, sw, ew, t, dtheta, dv, extra)


def _check_windows(
    t: np.ndarray,
    sw: tuple[float, float],
    ew: tuple[float, float],
    rate: float,
    where: str,
    name: str,
) -> None:
    # Increment k covers (t[k-1], t[k]]; the first covers one sample period before t[0].
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0 / rate
    data_start = float(t[0]) - dt
    tol = 1e-6 * dt
    for label, (a, b) in (("start_window_s", sw), ("end_window_s", ew)):
        if a < data_start - tol or b > float(t[-1]) + tol:
            raise RecordingError(
                f"{name}: {where} {label} [{a}, {b}] lies outside the data "
                f"({data_start:.6g} .. {float(t[-1]):.6g} s)"
            )
        n = int(np.count_nonzero((t > a) & (t <= b)))
        if n < MIN_WINDOW_SAMPLES or b - a < MIN_WINDOW_S:
            raise RecordingError(
                f"{name}: {where} {label} [{a}, {b}] is too short ({n} samples, {b - a:.6g} s; "
                f"need at least {MIN_WINDOW_SAMPLES} samples and {MIN_WINDOW_S} s)"
            )
    if sw[1] > ew[0]:
        raise RecordingError(
            f"{name}: {where} start_window_s {list(sw)} does not end before "
            f"end_window_s {list(ew)} begins"
        )

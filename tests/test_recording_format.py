"""Recording format v1: round trip, forward compatibility, and one-line errors on bad files."""

from __future__ import annotations

import copy
import io
import json
from pathlib import Path

import numpy as np
import pytest

from station.recording import (
    MIN_WINDOW_SAMPLES,
    Recording,
    RecordingError,
    SequenceRecord,
    Site,
    load_recording,
    recording_from_bytes,
    recording_to_bytes,
    save_recording,
)
from station.srt.sequences import SEQUENCES

RATE = 100.0
N = 400  # 4 s at 100 Hz


def _meta() -> dict:
    return {
        "format": "srt-recording",
        "version": 1,
        "site": {"latitude_deg": 45.0, "height_m": 120.0, "gravity_mps2": 9.80665,
                 "fixture_heading_deg": 30.0},
        "imu": {"sample_rate_hz": RATE, "serial": "SN-0001"},
        "sequences": [
            {"key": "s0", "id": "1", "inner_deg": 0.0, "outer_deg": 0.0,
             "rotations": [["Y", 360.0]], "rate_dps": 30.0,
             "start_window_s": [0.0, 1.0], "end_window_s": [3.0, 4.0]},
            {"key": "s1", "id": "13", "inner_deg": 0.0, "outer_deg": 0.0,
             "rotations": [["Z", 180.0], ["Y", 180.0]], "rate_dps": 30.0,
             "start_window_s": [0.0, 1.0], "end_window_s": [3.0, 4.0]},
        ],
    }  # fmt: skip


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    out = {}
    for key in ("s0", "s1"):
        out[f"{key}_t"] = np.arange(1, N + 1) / RATE
        out[f"{key}_dtheta"] = rng.normal(0, 1e-6, (N, 3))
        out[f"{key}_dv"] = rng.normal(0, 1e-3, (N, 3))
    return out


def _npz(meta: dict | str | None, arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    entries = dict(arrays)
    if meta is not None:
        entries["meta"] = np.array(meta if isinstance(meta, str) else json.dumps(meta))
    np.savez_compressed(buf, **entries)
    return buf.getvalue()


def test_round_trip_through_file_keeps_everything(tmp_path: Path):
    meta = _meta()
    meta["station"] = {"id": "ST-7"}  # unknown top-level field
    meta["imu"]["firmware"] = "2.1"  # unknown imu field
    meta["sequences"][0]["attempt"] = 2  # unknown sequence field
    rec = recording_from_bytes(_npz(meta, _arrays()))
    assert rec.site == Site(45.0, 120.0, 30.0, 9.80665)
    assert rec.sample_rate_hz == RATE and rec.serial == "SN-0001"
    assert [s.key for s in rec.sequences] == ["s0", "s1"]
    assert rec.sequences[1].spec == SEQUENCES["13"]
    assert rec.sequences[0].extra == {"attempt": 2}
    assert rec.meta_extra == {"station": {"id": "ST-7"}, "imu": {"firmware": "2.1"}}
    path = tmp_path / "run.npz"
    save_recording(path, rec)
    back = load_recording(path)
    assert back.meta_extra == rec.meta_extra and back.site == rec.site
    for a, b in zip(rec.sequences, back.sequences, strict=True):
        assert (a.key, a.spec, a.rate_dps, a.extra) == (b.key, b.spec, b.rate_dps, b.extra)
        assert a.start_window_s == b.start_window_s and a.end_window_s == b.end_window_s
        for f in ("t", "dtheta", "dv"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    raw = json.loads(np.load(path)["meta"].item())
    assert raw["station"] == {"id": "ST-7"} and raw["imu"]["firmware"] == "2.1"
    assert raw["sequences"][0]["attempt"] == 2


def test_built_recording_bytes_round_trip_without_gravity():
    t = np.arange(1, N + 1) / RATE
    seq = SequenceRecord("a", SEQUENCES["3"], 20.0, (0.0, 1.0), (3.0, 4.0), t,
                         np.zeros((N, 3)), np.ones((N, 3)))  # fmt: skip
    rec = Recording(Site(10.0), RATE, "X", (seq,))
    back = recording_from_bytes(recording_to_bytes(rec))
    assert back.site.gravity_mps2 is None and back.site.g == Site(10.0).g
    assert back.sequences[0].spec.rotations == SEQUENCES["3"].rotations
    meta = json.loads(np.load(io.BytesIO(recording_to_bytes(rec)))["meta"].item())
    assert "gravity_mps2" not in meta["site"]


def test_same_recording_gives_the_same_bytes_at_any_time(monkeypatch):
    """The fleet stores a station's recording with its sha256 and serves it back: a second
    export of the same run must be the same bytes. numpy 2 writes fixed zip entry times
    (older versions wrote the clock's): this holds it to that."""
    import time
    import zipfile

    rec = recording_from_bytes(_npz(_meta(), _arrays()))
    monkeypatch.setattr(time, "time", lambda: 1.0e9)  # 2001
    first = recording_to_bytes(rec)
    monkeypatch.setattr(time, "time", lambda: 2.0e9)  # 2033
    second = recording_to_bytes(rec)
    assert first == second
    # The same archive numpy writes: the same entries, deflated, and numpy reads it.
    names = sorted(zipfile.ZipFile(io.BytesIO(first)).namelist())
    assert names == sorted(zipfile.ZipFile(io.BytesIO(_npz(_meta(), _arrays()))).namelist())
    assert all(i.compress_type == zipfile.ZIP_DEFLATED
               for i in zipfile.ZipFile(io.BytesIO(first)).infolist())
    with np.load(io.BytesIO(first)) as z:
        np.testing.assert_array_equal(z["s1_dv"], _arrays()["s1_dv"])


def _edit_meta(fn):
    def make():
        meta = _meta()
        fn(meta)
        return _npz(meta, _arrays())
    return make


def _edit_arrays(fn):
    def make():
        arrays = _arrays()
        fn(arrays)
        return _npz(_meta(), arrays)
    return make


def _set(d: dict, path: str, value):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    d[keys[-1]] = value


def _delete(d: dict, path: str):
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d[k]
    del d[keys[-1]]


def _nan(a: dict):
    a["s1_dv"][17, 2] = np.nan


def _inf(a: dict):
    a["s0_dtheta"][3, 0] = np.inf


def _not_increasing(a: dict):
    a["s0_t"][100] = a["s0_t"][99]


BAD_CASES = {
    "not a zip": (lambda: b"hello, this is not an archive", "not a recording"),
    "no meta": (lambda: _npz(None, _arrays()), "no 'meta'"),
    "meta not json": (lambda: _npz("{not json", _arrays()), "not valid JSON"),
    "wrong format": (_edit_meta(lambda m: _set(m, "format", "csv")), "meta.format"),
    "wrong version": (_edit_meta(lambda m: _set(m, "version", 2)), "version 2 is not supported"),
    "no site": (_edit_meta(lambda m: _delete(m, "site")), "no 'site'"),
    "no imu": (_edit_meta(lambda m: _delete(m, "imu")), "no 'imu'"),
    "no sequences": (_edit_meta(lambda m: _delete(m, "sequences")), "no 'sequences'"),
    "no latitude": (_edit_meta(lambda m: _delete(m, "site.latitude_deg")), "latitude_deg"),
    "no heading": (_edit_meta(lambda m: _delete(m, "site.fixture_heading_deg")), "heading_deg"),
    "no height nor gravity": (
        _edit_meta(lambda m: (_delete(m, "site.height_m"), _delete(m, "site.gravity_mps2"))),
        "no 'height_m'"),
    "no sample rate": (_edit_meta(lambda m: _delete(m, "imu.sample_rate_hz")), "sample_rate_hz"),
    "zero sample rate": (_edit_meta(lambda m: _set(m, "imu.sample_rate_hz", 0)), "positive"),
    "sequence no key": (_edit_meta(lambda m: _delete(m, "sequences.1.key")), "no 'key'"),
    "sequence no rotations": (
        _edit_meta(lambda m: _delete(m, "sequences.1.rotations")), "'s1' has no 'rotations'"),
    "sequence no window": (
        _edit_meta(lambda m: _delete(m, "sequences.0.end_window_s")), "'s0' has no 'end_window_s'"),
    "duplicate keys": (_edit_meta(lambda m: _set(m, "sequences.1.key", "s0")), "duplicate"),
    "unknown axis": (
        _edit_meta(lambda m: _set(m, "sequences.0.rotations", [["Q", 90.0]])), "unknown rotation"),
    "not executable": (
        _edit_meta(lambda m: _set(m, "sequences.0.rotations", [["X", 90.0]])), "rotation 1"),
    "inverted window": (
        _edit_meta(lambda m: _set(m, "sequences.0.start_window_s", [1.0, 0.5])), "inverted"),
    "window outside data": (
        _edit_meta(lambda m: _set(m, "sequences.1.end_window_s", [3.0, 5.0])), "outside the data"),
    "window too short": (
        _edit_meta(lambda m: _set(m, "sequences.0.start_window_s", [0.0, 0.05])), "too short"),
    "windows overlap": (
        _edit_meta(lambda m: _set(m, "sequences.0.end_window_s", [0.5, 4.0])), "not end before"),
    "missing array": (_edit_arrays(lambda a: a.pop("s1_dv")), "no array 's1_dv'"),
    "wrong dtype": (_edit_arrays(lambda a: a.update(s0_t=a["s0_t"].astype(np.float32))), "dtype"),
    "wrong shape": (_edit_arrays(lambda a: a.update(s0_dtheta=a["s0_dtheta"][:, :2])), "shape"),
    "t not 1-d": (_edit_arrays(lambda a: a.update(s0_t=a["s0_t"][:, None])), "shape"),
    "length mismatch": (_edit_arrays(lambda a: a.update(s1_dv=a["s1_dv"][:-1])), "differ in len"),
    "nan": (_edit_arrays(_nan), "'s1_dv' holds 1 NaN"),
    "inf": (_edit_arrays(_inf), "'s0_dtheta' holds 1 NaN or infinite"),
    "t not increasing": (_edit_arrays(_not_increasing), "not strictly increasing"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_malformed_recording_gives_one_line_error_naming_it(case: str, tmp_path: Path):
    make, expected = BAD_CASES[case]
    path = tmp_path / "bad.npz"
    path.write_bytes(make())
    with pytest.raises(RecordingError) as info:
        load_recording(path)
    message = str(info.value)
    assert "\n" not in message
    assert expected in message
    assert str(path) in message


def test_height_may_be_left_out_when_gravity_is_surveyed():
    meta = _meta()
    del meta["site"]["height_m"]
    rec = recording_from_bytes(_npz(meta, _arrays()))
    assert rec.site.g == 9.80665


def test_minimum_window_is_in_samples_too():
    # 9 samples over 0.9 s at 10 Hz: long enough in time, too few samples.
    meta = _meta()
    meta["imu"]["sample_rate_hz"] = 10.0
    arrays = _arrays()
    for key in ("s0", "s1"):
        arrays[f"{key}_t"] = np.arange(1, N + 1) / 10.0
        meta["sequences"][int(key[1])]["end_window_s"] = [30.0, 40.0]
    bad = copy.deepcopy(meta)
    bad["sequences"][0]["start_window_s"] = [0.0, (MIN_WINDOW_SAMPLES - 1) / 10.0]
    with pytest.raises(RecordingError, match="9 samples"):
        recording_from_bytes(_npz(bad, arrays))
    meta["sequences"][0]["start_window_s"] = [0.0, MIN_WINDOW_SAMPLES / 10.0]
    assert recording_from_bytes(_npz(meta, arrays)).sequences[0].start_window_s == (0.0, 1.0)


def test_unreadable_path_is_a_recording_error(tmp_path: Path):
    with pytest.raises(RecordingError, match="cannot read"):
        load_recording(tmp_path / "missing.npz")

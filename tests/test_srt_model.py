"""The error model against the seed's worked examples (docs/srt-math.md section 9)."""

from __future__ import annotations

import numpy as np
import pytest

from station.srt import SEQUENCES, TABLE1_ORDER, predict
from station.srt.gyro_bias import SequenceTiming, gyro_bias_effect
from station.srt.observability import structural
from station.srt.params import PARAM_NAMES
from station.srt.sequences import Sequence, SequenceError, fixture_moves

G = 9.80665


@pytest.fixture(params=range(5))
def errors(request: pytest.FixtureRequest) -> dict[str, float]:
    rng = np.random.default_rng(request.param)
    return {n: float(rng.normal(0, 1e-3 if n in ("lx", "ly", "lz") else 1e-4)) for n in PARAM_NAMES}


def _expected(seq: str, e: dict[str, float], g: float) -> tuple[list[float], float, float]:
    """The closed forms of docs/srt-math.md section 9, written out independently."""
    pi = np.pi
    if seq == "3":
        d = -g * (e["lxx"] - e["lxxx"]) + e["lx"]
        return [0, -2 * pi * g * (e["kzz"] + e["kzzz"]), 0], d, d
    if seq == "5":
        d = -g * (e["lzz"] - e["lzzz"]) + e["lz"]
        return [4 * g * e["nzx"], 0, 0], d, d
    if seq == "6":
        d = -g * (e["lxx"] - e["lxxx"]) + e["lx"]
        return [0, 4 * g * e["nxy"], 0], d, d
    if seq == "7":
        return (
            [2 * g * (e["mxy"] + e["nxy"] / 2), 0, -pi * g * (e["kxx"] + e["kxxx"]) - 2 * e["lz"]],
            -g * (e["lyy"] - e["lyyy"]) + e["ly"],
            -g * (e["lyy"] + e["lyyy"]) - e["ly"],
        )
    if seq == "13":
        return (
            [
                pi * g * (e["kyy"] + e["kyyy"]) - g * e["nzx"] + 2 * g * e["mxz"],
                -2 * (g * e["nyz"] + e["ly"]),
                0,
            ],
            -g * (e["lzz"] - e["lzzz"]) + e["lz"],
            -g * (e["lzz"] + e["lzzz"]) - e["lz"],
        )
    raise AssertionError(seq)


@pytest.mark.parametrize("seq", ["3", "5", "6", "7", "13"])
def test_predict_reproduces_the_worked_examples(seq: str, errors: dict[str, float]) -> None:
    m = predict(SEQUENCES[seq], errors=errors, g=G)
    dah, ds, de = _expected(seq, errors, G)
    scale = G * 1e-3  # the size of the terms: machine precision relative to it
    np.testing.assert_allclose(m.dA_H, dah, rtol=0, atol=1e-14 * scale)
    assert m.down_start == pytest.approx(ds, abs=1e-14 * scale)
    assert m.down_end == pytest.approx(de, abs=1e-14 * scale)


@pytest.mark.parametrize("f_meas", [0.5, 0.3])
def test_gyro_bias_effect_reproduces_the_closed_forms(f_meas: float) -> None:
    g, beta, t = G, np.deg2rad(30.0), 10.0
    bx, by, bz = np.deg2rad(np.array([3.0, -4.0, 5.0])) / 3600
    pi, f = np.pi, f_meas
    expected = {
        "3": [0, -2 * pi * g * (1 / beta + t / (2 * pi)) * bz, g * t * by],
        "5": [4 * g * ((bx + bz) / beta - t * by / 4), g * t * bx, 0],
        "6": [0, 4 * g * ((bx + by) / beta - t * bz / 4), g * t * by],
        "7": [
            2 * g * (by / beta + t * (1 - 2 * f) * bz / 2),
            0,
            -pi * g * (1 / beta + t / pi) * bx,
        ],
        "13": [
            -g * ((2 * bx - pi * by) / beta + t * (1 - 2 * f) * by),
            -2 * g * ((by + bz) / beta - t * bx / 2),
            0,
        ],
    }
    for sid, exp in expected.items():
        s = SEQUENCES[sid]
        timing = SequenceTiming((beta,) * len(s.rotations), (0.0,) * len(s.rotations), t, f)
        e = gyro_bias_effect(s, [bx, by, bz], timing, g)
        np.testing.assert_allclose(e, exp, rtol=0, atol=1e-15, err_msg=f"sequence {sid}")


def test_table1_observes_all_24_and_asymmetry_needs_1a_to_3a() -> None:
    full = structural([SEQUENCES[k] for k in TABLE1_ORDER], 9.80665)
    assert full.rank == 24 and full.complete and full.n_measurements == 68
    without = structural([SEQUENCES[k] for k in TABLE1_ORDER if "a" not in k], 9.80665)
    assert without.rank == 21
    assert set(without.unobservable) == {"kxx", "kyy", "kzz", "kxxx", "kyyy", "kzzz"}
    assert "cannot separate" in without.describe()


def test_fixture_moves_follow_section_2() -> None:
    moves = fixture_moves(SEQUENCES["13"])
    assert [(m.axis, m.delta_deg) for m in moves] == [("inner", 180.0), ("outer", -180.0)]
    assert [(m.axis, m.delta_deg) for m in fixture_moves(SEQUENCES["7"])] == [("outer", 180.0)]
    assert np.allclose(SEQUENCES["7"].u_down_start(), [0, 1, 0])


def test_user_sequence_with_unreachable_rotation_is_rejected_by_name() -> None:
    with pytest.raises(SequenceError, match=r"sequence U1: rotation 2 \(\+90 X\)"):
        Sequence.from_dict(
            {"id": "U1", "inner_deg": 0, "outer_deg": 0, "rotations": [["Y", 90], ["X", 90]]}
        )
    with pytest.raises(SequenceError, match="unknown rotation axis 'Q'"):
        Sequence.from_dict({"id": "U2", "inner_deg": 0, "outer_deg": 0, "rotations": [["Q", 90]]})
    ok = Sequence.from_dict(
        {"id": "U3", "inner_deg": 0, "outer_deg": 0, "rotations": [["-Y", 90], ["Z", 90]]}
    )
    assert ok.rotations[0].angle_deg == -90.0  # a negative axis becomes a negative angle

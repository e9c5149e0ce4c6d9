"""Rotation sequences as data: Table 1 of docs/srt-math.md section 3, and user-defined ones.

A sequence is a start orientation of the two-axis fixture (inner and outer angles) and an
ordered list of turns about IMU axes. Every turn must be about an IMU axis that lies along
one of the fixture axes at that moment (docs/srt-math.md section 2); `fixture_moves` derives the
fixture axis motions and `Sequence.from_dict` rejects a sequence that breaks the rule.
"""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence as SeqType
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from station.srt.rotation import axis_angle, rot_y, rot_z

AXIS_LETTERS = "XYZ"
FixtureAxis = Literal["inner", "outer"]
_ALIGN_TOL = 1e-9


class SequenceError(ValueError):
    """A sequence definition is malformed or cannot be executed by the fixture."""


@dataclass(frozen=True)
class Rotation:
    """One turn: about IMU axis `axis` (0 = x, 1 = y, 2 = z), by signed `angle_deg`."""

    axis: int
    angle_deg: float

    @property
    def u(self) -> np.ndarray:
        """Unit vector of the turn axis in B_i,Strt, shape (3,)."""
        e = np.zeros(3)
        e[self.axis] = 1.0
        return e

    @property
    def theta(self) -> float:
        """Signed turn angle, rad."""
        return float(np.deg2rad(self.angle_deg))

    def as_pair(self) -> list[Any]:
        return [AXIS_LETTERS[self.axis], self.angle_deg]

    def __str__(self) -> str:
        return f"{self.angle_deg:+g} {AXIS_LETTERS[self.axis]}"

    @classmethod
    def parse(cls, axis: str, angle_deg: float) -> Rotation:
        """From an axis letter with optional sign ("Y", "-Z", "+x") and signed degrees.

        A turn about a negative axis is stored as the opposite turn about the positive
        axis, so that Sign(theta) in eq. [3] is the sign of the rate the gyro sees.
        """
        if not isinstance(axis, str):
            raise SequenceError(f"rotation axis must be a letter X, Y or Z, got {axis!r}")
        text = axis.strip().upper()
        sign = 1.0
        if text[:1] in "+-" and len(text) > 1:
            sign = -1.0 if text[0] == "-" else 1.0
            text = text[1:]
        if len(text) != 1 or text not in AXIS_LETTERS:
            raise SequenceError(f"unknown rotation axis {axis!r}: use X, Y or Z, optionally signed")
        try:
            angle = float(angle_deg)
        except (TypeError, ValueError):
            raise SequenceError(f"rotation angle must be a number, got {angle_deg!r}") from None
        if not np.isfinite(angle) or angle == 0.0:
            raise SequenceError(f"rotation angle must be finite and non-zero, got {angle_deg!r}")
        return cls(AXIS_LETTERS.index(text), sign * angle)


@dataclass(frozen=True)
class FixtureMove:
    """A fixture axis motion: `axis` turns by `delta_deg` (signed)."""

    axis: FixtureAxis
    delta_deg: float


@dataclass(frozen=True)
class Sequence:
    """A rotation sequence: start angles of the fixture and turns about IMU axes."""

    id: str
    inner_deg: float
    outer_deg: float
    rotations: tuple[Rotation, ...]

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Sequence:
        """From {"id", "inner_deg", "outer_deg", "rotations": [["Y", 360.0], ...]}.

        Validates that the fixture can execute every rotation; raises SequenceError with
        a message naming the sequence and the offending rotation otherwise.
        """
        sid = str(d.get("id", "?"))
        for key in ("inner_deg", "outer_deg", "rotations"):
            if key not in d:
                raise SequenceError(f"sequence {sid}: missing '{key}'")
        try:
            inner = float(d["inner_deg"])
            outer = float(d["outer_deg"])
        except (TypeError, ValueError):
            raise SequenceError(f"sequence {sid}: start angles must be numbers") from None
        if not (np.isfinite(inner) and np.isfinite(outer)):
            raise SequenceError(f"sequence {sid}: start angles must be finite")
        rots_in = d["rotations"]
        if not isinstance(rots_in, SeqType) or isinstance(rots_in, str) or not rots_in:
            raise SequenceError(f"sequence {sid}: 'rotations' must be a non-empty list")
        rots = []
        for i, r in enumerate(rots_in):
            if isinstance(r, str) or not isinstance(r, SeqType) or len(r) != 2:
                raise SequenceError(
                    f"sequence {sid}: rotation {i + 1} must be [axis, degrees], got {r!r}"
                )
            try:
                rots.append(Rotation.parse(r[0], r[1]))
            except SequenceError as e:
                raise SequenceError(f"sequence {sid}: rotation {i + 1}: {e}") from None
        seq = cls(sid, inner, outer, tuple(rots))
        fixture_moves(seq)  # validates
        return seq

    def as_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "inner_deg": self.inner_deg,
            "outer_deg": self.outer_deg,
            "rotations": [r.as_pair() for r in self.rotations],
        }

    # -- geometry -----------------------------------------------------------------------
    def c_b_f_start(self) -> np.ndarray:
        """Nominal C_B^F at the sequence start: Ry(outer) Rz(inner), shape (3, 3)."""
        return fixture_attitude(self.inner_deg, self.outer_deg)

    def u_down_start(self) -> np.ndarray:
        """Nominal u_Dwn^BStrt, shape (3,): the down direction in the start frame."""
        return self.c_b_f_start().T @ np.array([0.0, 0.0, 1.0])

    def rotation_frames(self) -> np.ndarray:
        """C_Bi,Strt^BStrt for i = 1 .. n+1, shape (n + 1, 3, 3) (eq. [3] recursion)."""
        out = [np.eye(3)]
        for r in self.rotations:
            out.append(out[-1] @ axis_angle(r.u, r.theta))
        return np.array(out)

    def c_end_start(self) -> np.ndarray:
        """Nominal C_BEnd^BStrt, shape (3, 3)."""
        return self.rotation_frames()[-1]

    def end_angles(self) -> tuple[float, float]:
        """Nominal (inner_deg, outer_deg) after all rotations."""
        inner, outer = self.inner_deg, self.outer_deg
        for m in fixture_moves(self):
            if m.axis == "inner":
                inner += m.delta_deg
            else:
                outer += m.delta_deg
        return inner, outer

    @property
    def total_angle_deg(self) -> float:
        return float(sum(abs(r.angle_deg) for r in self.rotations))

    def describe(self) -> str:
        return ", ".join(str(r) for r in self.rotations)


def fixture_attitude(inner_deg: float, outer_deg: float) -> np.ndarray:
    """Nominal C_B^F = Ry(outer) Rz(inner) (docs/srt-math.md section 2)."""
    return rot_y(np.deg2rad(outer_deg)) @ rot_z(np.deg2rad(inner_deg))


def fixture_moves(seq: Sequence) -> list[FixtureMove]:
    """The fixture axis motions that execute `seq`, one per rotation (docs/srt-math.md section 2).

    A turn about u = +/-z_B is done by the inner axis (inner changes by theta (u . z_B));
    otherwise by the outer axis when C_B^F u = +/-y_F (outer changes by theta (y_F . C_B^F u)).
    Raises SequenceError naming the rotation that lies along neither fixture axis.
    """
    c_bf = seq.c_b_f_start()
    y_f = np.array([0.0, 1.0, 0.0])
    moves: list[FixtureMove] = []
    for i, r in enumerate(seq.rotations):
        u = r.u
        if r.axis == 2:
            moves.append(FixtureMove("inner", r.angle_deg))
        else:
            along = c_bf @ u
            proj = float(y_f @ along)
            if abs(abs(proj) - 1.0) > _ALIGN_TOL:
                where = np.round(along, 6) + 0.0
                raise SequenceError(
                    f"sequence {seq.id}: rotation {i + 1} ({r}) is about IMU axis "
                    f"{AXIS_LETTERS[r.axis]}, which points along {where.tolist()} in the fixture "
                    "frame at that moment, not along the inner (IMU z) or outer (fixture y) axis"
                )
            moves.append(FixtureMove("outer", r.angle_deg * round(proj)))
        c_bf = c_bf @ axis_angle(u, r.theta)
    return moves


_TABLE1: tuple[tuple[str, float, float, tuple[tuple[str, float], ...]], ...] = (
    ("1", 0, 0, (("Y", 360),)),
    ("2", 90, 0, (("X", 360),)),
    ("3", 0, -90, (("Z", 360),)),
    ("1a", 0, 0, (("Y", -360),)),
    ("2a", 90, 0, (("X", -360),)),
    ("3a", 0, -90, (("Z", -360),)),
    ("4", 0, 0, (("Y", 180), ("Z", 180), ("Y", 180), ("Z", 180))),
    ("5", 90, 0, (("X", 180), ("Z", 180), ("X", 180), ("Z", 180))),
    ("6", 0, -90, (("Y", 180), ("Z", 90), ("X", 180), ("Z", 90),
                   ("Y", 180), ("Z", 90), ("X", 180), ("Z", 90))),
    ("7", 90, 90, (("X", 180),)),
    ("8", 90, 0, (("X", 180),)),
    ("9", 0, -90, (("Z", 180),)),
    ("10", 90, 90, (("Z", 180),)),
    ("11", 0, 0, (("Y", 180),)),
    ("12", 0, -90, (("Y", 180),)),
    ("13", 0, 0, (("Z", 180), ("Y", 180))),
    ("14", 90, 0, (("Z", 180), ("X", 180))),
)  # fmt: skip

#: Table 1 of docs/srt-math.md section 3, keyed by id ("1" ... "14", "1a", "2a", "3a").
SEQUENCES: dict[str, Sequence] = {
    sid: Sequence.from_dict({"id": sid, "inner_deg": i, "outer_deg": o, "rotations": rots})
    for sid, i, o, rots in _TABLE1
}

#: The Table 1 order of a full improved SRT run.
TABLE1_ORDER: tuple[str, ...] = tuple(sid for sid, *_ in _TABLE1)


def sequence_from_spec(spec: Mapping[str, Any]) -> Sequence:
    """A sequence from a recording or profile entry: `rotations` always wins.

    docs/formats.md section 1.
    """
    return Sequence.from_dict(spec)

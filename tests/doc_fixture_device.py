"""A fixture controller written for the tests from docs/fixture-register-map.md alone.

Plain asyncio Modbus TCP (MBAP header, functions 3, 6 and 16, exception responses), not
pymodbus and not station.sim.fixture_server: it shares the document with the station,
not its assumptions. Register numbers are spelled out here as the document gives them.

It drives two axis objects of the physics model (`move_absolute(t, target, vel, acc,
dec)`, `run_at_rate(t, rate, acc)`, `stop(t, dec)`, `state(t)`), and behaves as a
plausible real controller: its servo rings after every motion (reported by the encoder;
MOVING clears before IN_POSITION), its watchdog trips also when idle, and it can answer
one Modbus exception at a given fixture time.
"""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

# docs/fixture-register-map.md, sections 2 and 3
AXIS_BASES = {"inner": 0x000, "outer": 0x040}
GLOBAL = 0x100
CONTROL, MODE, TARGET_POS, TARGET_VEL, ACCEL, DECEL, CMD_SEQ = 0, 1, 2, 4, 6, 8, 10
STATUS, FAULT_CODE, ACT_POS, ACT_VEL, POS_ERR, ACK, REJ_SEQ, REJ_CODE = (
    16, 17, 18, 20, 22, 24, 25, 26)
ESTOP_STATUS, SW_STOP, HEARTBEAT, HB_TIMEOUT, DEVICE_ID, FIRMWARE, MAP_VERSION = range(7)
ENABLE, START, STOP, HOME, FAULT_RESET = 1, 2, 4, 8, 16
READY, ENABLED, MOVING, IN_POSITION, HOMED, AT_RATE, FAULT = 1, 2, 4, 8, 16, 32, 64
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS = 1, 2


def _f32(hi: int, lo: int) -> float:
    return struct.unpack(">f", struct.pack(">HH", hi, lo))[0]


def _regs(x: float) -> tuple[int, int]:
    hi, lo = struct.unpack(">HH", struct.pack(">f", x))
    return hi, lo


@dataclass
class Ring:
    """Encoder-visible servo ring after each motion end (deg, Hz, 1/s)."""

    amplitude: float = 0.025
    freq: float = 3.0
    decay: float = 2.5

    def at(self, dt: float) -> float:
        return self.amplitude * math.exp(-self.decay * dt) * math.sin(2 * math.pi * self.freq * dt)

    def envelope(self, dt: float) -> float:
        return self.amplitude * math.exp(-self.decay * dt)


@dataclass
class DocAxis:
    model: object
    ring: Ring
    window: float = 0.002  # deg: this controller's in-position window
    settle: float = 0.3  # s it must stay inside the window
    regs: list[int] = field(default_factory=lambda: [0] * 11)  # +0 .. +10, as written
    enabled: bool = False
    homed: bool = False
    fault: int = 0
    zero: float = 0.0
    target: float | None = None
    abandoned: bool = False
    rate_mode: bool = False
    end: float = -math.inf  # when the last profile ended (or will)
    travel: float = 1.0
    homing_to: float | None = None
    ack: int = 0
    rej_seq: int = 0
    rej_code: int = 0

    def pos(self, t: float) -> float:
        st = self.model.state(t)  # type: ignore[attr-defined]
        p = st.pos_deg - self.zero
        if not st.moving and math.isfinite(self.end) and t > self.end and not self.rate_mode:
            p += self.travel * self.ring.at(t - self.end)
        return p

    def in_position(self, t: float) -> bool:
        st = self.model.state(t)  # type: ignore[attr-defined]
        if st.moving or self.target is None or self.abandoned or self.rate_mode:
            return False
        quiet_since = t - self.settle
        return (quiet_since >= self.end and self.ring.envelope(quiet_since - self.end)
                < self.window and abs(self.target - self.pos(t)) < self.window)


class DocFixtureDevice:
    """`async with DocFixtureDevice(fixture, now)`: serves on 127.0.0.1, `.port`.

    fixture: an object with `inner` and `outer` axis models; now(): fixture time, s.
    """

    def __init__(self, fixture: object, now: Callable[[], float], *,
                 exception_at_s: float | None = None, exception_code: int = 4) -> None:
        self.fixture = fixture
        self.now = now
        self.axes = {n: DocAxis(getattr(fixture, n), Ring()) for n in AXIS_BASES}
        self.sw_stop = 0
        self.heartbeat = 0
        self.hb_timeout_ms = 1000
        self.hb_changed = now()
        self.exception_at_s = exception_at_s
        self.exception_code = exception_code
        self.exceptions_sent: list[tuple[float, int, int]] = []
        self.requests = 0
        self.watchdog_trips: list[float] = []  # fixture times
        self.first_heartbeat_at: float | None = None
        self.last_heartbeat_at: float | None = None
        self._server: asyncio.Server | None = None
        self._tick: asyncio.Task | None = None

    # -- life cycle ----------------------------------------------------------------------

    async def start(self) -> DocFixtureDevice:
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        self._tick = asyncio.create_task(self._ticker())
        return self

    async def stop(self) -> None:
        if self._tick is not None:
            self._tick.cancel()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    async def __aenter__(self) -> DocFixtureDevice:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def port(self) -> int:
        assert self._server is not None
        return self._server.sockets[0].getsockname()[1]

    async def _ticker(self) -> None:
        while True:
            self._controller(self.now())
            await asyncio.sleep(0.005)

    # -- Modbus TCP ------------------------------------------------------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                header = await reader.readexactly(7)
                tid, proto, length, unit = struct.unpack(">HHHB", header)
                pdu = await reader.readexactly(length - 1)
                answer = self._pdu(pdu)
                writer.write(struct.pack(">HHHB", tid, proto, len(answer) + 1, unit) + answer)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    def _pdu(self, pdu: bytes) -> bytes:
        self.requests += 1
        fc = pdu[0]
        t = self.now()
        self._controller(t)
        if self.exception_at_s is not None and t >= self.exception_at_s:
            self.exception_at_s = None
            self.exceptions_sent.append((t, fc, self.exception_code))
            return bytes([fc | 0x80, self.exception_code])
        try:
            if fc == 3:
                address, count = struct.unpack(">HH", pdu[1:5])
                values = [self._read(address + i, t) for i in range(count)]
                return bytes([3, 2 * count]) + struct.pack(f">{count}H", *values)
            if fc == 6:
                address, value = struct.unpack(">HH", pdu[1:5])
                self._write(address, [value], t)
                return pdu[:5]
            if fc == 16:
                address, count, nbytes = struct.unpack(">HHB", pdu[1:6])
                values = list(struct.unpack(f">{count}H", pdu[6:6 + nbytes]))
                self._write(address, values, t)
                return pdu[:5]
        except KeyError:
            return bytes([fc | 0x80, ILLEGAL_ADDRESS])
        return bytes([fc | 0x80, ILLEGAL_FUNCTION])

    # -- registers ---------------------------------------------------------------------------

    def _where(self, address: int) -> tuple[str | None, int]:
        if GLOBAL <= address <= GLOBAL + MAP_VERSION:
            return None, address - GLOBAL
        for name, base in AXIS_BASES.items():
            off = address - base
            if 0 <= off <= CMD_SEQ or STATUS <= off <= REJ_CODE:
                return name, off
        raise KeyError(address)

    def _read(self, address: int, t: float) -> int:
        name, off = self._where(address)
        if name is None:
            return [0, self.sw_stop, self.heartbeat, self.hb_timeout_ms, 0x5352, 0x0203, 1][off]
        ax = self.axes[name]
        if off <= CMD_SEQ:
            return ax.regs[off]
        st = ax.model.state(t)  # type: ignore[attr-defined]
        pos = ax.pos(t)
        err = 0.0 if ax.target is None or ax.rate_mode else ax.target - pos
        bits = (0 if ax.fault else READY) | (ENABLED if ax.enabled else 0)
        bits |= (MOVING if st.moving else 0) | (IN_POSITION if ax.in_position(t) else 0)
        bits |= (HOMED if ax.homed else 0) | (FAULT if ax.fault else 0)
        if ax.rate_mode and abs(st.vel_dps - _f32(*ax.regs[TARGET_VEL:TARGET_VEL + 2])) < 1e-6:
            bits |= AT_RATE
        f32s = {ACT_POS: pos, ACT_VEL: st.vel_dps, POS_ERR: err}
        for reg, value in f32s.items():
            if off in (reg, reg + 1):
                return _regs(value)[off - reg]
        return {STATUS: bits, FAULT_CODE: ax.fault, ACK: ax.ack, REJ_SEQ: ax.rej_seq,
                REJ_CODE: ax.rej_code}[off]

    def _write(self, address: int, values: list[int], t: float) -> None:
        targets = [self._where(address + i) for i in range(len(values))]
        for (name, off), _ in zip(targets, values, strict=True):
            if (name is None and off not in (SW_STOP, HEARTBEAT, HB_TIMEOUT)) or (
                    name is not None and off > CMD_SEQ):
                raise KeyError(address)  # read only
        for (name, off), v in zip(targets, values, strict=True):
            if name is None:
                if off == HEARTBEAT and v != self.heartbeat:
                    self.hb_changed = t
                    if self.first_heartbeat_at is None:
                        self.first_heartbeat_at = t
                    self.last_heartbeat_at = t
                if off == HB_TIMEOUT:
                    self.hb_changed = t
                    self.hb_timeout_ms = v
                if off == SW_STOP:
                    self.sw_stop = v
                    if v:
                        for ax in self.axes.values():
                            self._halt(ax, t)
                if off == HEARTBEAT:
                    self.heartbeat = v
                continue
            ax = self.axes[name]
            if off == CONTROL:
                edges = v & ~ax.regs[CONTROL]
                ax.regs[CONTROL] = v
                if edges:
                    self._command(ax, edges, t)
            else:
                ax.regs[off] = v

    # -- the controller -----------------------------------------------------------------------

    def _halt(self, ax: DocAxis, t: float) -> None:
        if ax.model.state(t).moving:  # type: ignore[attr-defined]
            ax.end = ax.model.stop(t, 360.0)  # type: ignore[attr-defined]
            ax.abandoned = True
        ax.rate_mode = False
        ax.homing_to = None

    def _command(self, ax: DocAxis, edges: int, t: float) -> None:
        seq = ax.regs[CMD_SEQ]
        reject = 0
        if edges & FAULT_RESET:
            ax.fault = 0
        if edges & ENABLE:
            if ax.fault:
                reject = 3
            else:
                ax.enabled = True
        if edges & STOP:
            dec = _f32(*ax.regs[DECEL:DECEL + 2])
            if ax.model.state(t).moving:  # type: ignore[attr-defined]
                ax.end = ax.model.stop(t, dec if dec > 0 else 90.0)  # type: ignore[attr-defined]
                ax.abandoned = True
            ax.rate_mode = False
        elif edges & (HOME | START):
            reject = reject or self._motion(ax, edges, t)
        if reject:
            ax.rej_seq, ax.rej_code = seq, reject
        else:
            ax.ack = seq

    def _motion(self, ax: DocAxis, edges: int, t: float) -> int:
        if ax.fault:
            return 3
        if self.sw_stop:
            return 5
        if not ax.enabled:
            return 1
        m = ax.model
        here = m.state(t).pos_deg  # type: ignore[attr-defined]
        if edges & HOME:
            index = 360.0 * round(here / 360.0)
            ax.end = m.move_absolute(t, index, 20.0, 40.0)  # type: ignore[attr-defined]
            ax.travel = 1.0 if index >= here else -1.0
            ax.homing_to, ax.homed, ax.rate_mode, ax.abandoned = index, False, False, False
            ax.target = index - ax.zero
            return 0
        mode = ax.regs[MODE]
        pos, vel, acc, dec = (_f32(*ax.regs[r:r + 2]) for r in (TARGET_POS, TARGET_VEL, ACCEL,
                                                                  DECEL))
        if mode not in (1, 2, 3):
            return 7
        if not (acc > 0 and math.isfinite(pos + vel + acc + dec)):
            return 8
        if mode == 3:
            m.run_at_rate(t, vel, acc)  # type: ignore[attr-defined]
            ax.rate_mode, ax.target, ax.end = True, None, math.inf
            return 0
        if not vel > 0:
            return 8
        if mode == 1 and not ax.homed:
            return 2
        if mode == 1:
            target = pos
        else:
            base = ax.target if ax.target is not None and not ax.abandoned else here - ax.zero
            target = base + pos
        ax.travel = 1.0 if target >= here - ax.zero else -1.0
        ax.end = m.move_absolute(t, target + ax.zero, vel, acc, dec if dec > 0 else None)  # type: ignore[attr-defined]
        ax.target, ax.abandoned, ax.rate_mode = target, False, False
        return 0

    def _controller(self, t: float) -> None:
        for ax in self.axes.values():
            if ax.homing_to is not None and t >= ax.end:
                ax.zero, ax.homed, ax.target, ax.homing_to = ax.homing_to, True, 0.0, None
        # The idle watchdog: trips whether or not an axis moves.
        if self.hb_timeout_ms and t - self.hb_changed > self.hb_timeout_ms / 1000.0:
            if any(ax.fault != 30 for ax in self.axes.values()):
                self.watchdog_trips.append(t)
            for ax in self.axes.values():
                if ax.fault != 30:
                    self._halt(ax, t)
                    ax.fault, ax.enabled = 30, False

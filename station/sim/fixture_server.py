"""Simulated two-axis fixture: a real pymodbus TCP server implementing register map v1.

The device is a pymodbus `SimDevice` whose async `action=` callback runs on every request
(pymodbus 3.16 calls it before a write lands in the registers, with the values to be
written): reads get the status registers rendered from the axis model at that moment,
writes are interpreted as the fixture firmware would (CONTROL rising edges, CMD_SEQ echo,
HEARTBEAT changes, SW_STOP). A background tick does what a fixture does unasked: the
heartbeat watchdog, soft limits, the end of homing.

Motion comes from the physics model (station.sim.physics): each axis is an object with
`move_absolute(t, target, vel, acc, dec) -> end`, `run_at_rate(t, rate, acc)`,
`stop(t, dec) -> end` and `state(t)`, and the fixture's time is `time_source()` (seconds of
simulated time, e.g. the physics model's command time, or scaled wall time). ACT_POS is the
commanded-frame (encoder) angle, zeroed by homing at the nearest whole turn; the axis
imperfections are truth the encoder cannot see.

Behaviours of real fixtures, as options of `SimFixtureConfig`: a ringing servo (`ring`:
the axes overshoot and ring after every motion, MOVING clears before IN_POSITION, see
station.sim.servo), an idle watchdog (`idle_watchdog`: fault 30 also when no axis moves),
a watchdog that never trips (`watchdog=False`), the minimal map without the optional
reject registers (`reject_registers=False`), another identity (`device_id`,
`map_version`), and Modbus exceptions injected at a given request or time
(`exceptions`, or `inject_exception`).

Fault injection for tests and demos: `inject_fault`, `set_estop`, `inject_exception`,
`response_delay_s`, `drop_connections`, `stop()` (the controller dies). Call them on the
event loop that runs the server (from another thread: `loop.call_soon_threadsafe`).

The heartbeat watchdog counts `time_source()` time: with a simulation faster than real
time, clients need HEARTBEAT_TIMEOUT_MS about `speed` times their wall-clock period.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from station.fixture import registers as R
from station.fixture.registers import AxisReg, ControlBit, GlobalReg, Mode, StatusBit
from station.sim.servo import RingingAxis, RingSpec


class AxisModel(Protocol):
    """What the fixture needs of an axis of the physics model (station.sim.physics.Axis)."""

    def move_absolute(
        self, t: float, target_deg: float, vel_dps: float, acc_dps2: float,
        dec_dps2: float | None = None,
    ) -> float: ...  # fmt: skip

    def run_at_rate(self, t: float, rate_dps: float, acc_dps2: float) -> None: ...

    def stop(self, t: float, dec_dps2: float) -> float: ...

    def state(self, t: float): ...  # AxisState(pos_deg, vel_dps, moving, target_deg)


class FixtureModel(Protocol):
    inner: AxisModel
    outer: AxisModel


@dataclass
class InjectedException:
    """Answer Modbus exception `code` instead of serving a request: the `at_request`-th
    request since start (1 = the first), or the first request at or after fixture time
    `at_time_s`; `count` requests in a row. `acted`: the controller acts on a write and
    then answers the exception, keeping the old register value (as a controller that
    consumes its command bits does): sending that write again would act twice, the case
    a client must not repeat blindly.
    `delay_s` > 0 answers that many wall seconds late instead (a timeout, when longer
    than the client's request timeout). `function` / `address`: only requests with that
    function code / start address count."""

    code: int = 4
    at_request: int | None = None
    at_time_s: float | None = None
    count: int = 1
    acted: bool = False
    delay_s: float = 0.0
    function: int | None = None
    address: int | None = None

    def __post_init__(self) -> None:
        if (self.at_request is None) == (self.at_time_s is None):
            raise ValueError("an injected exception needs exactly one of at_request, at_time_s")
        if not 1 <= self.code <= 255:
            raise ValueError(f"Modbus exception code must be 1..255, got {self.code}")
        if self.count < 1:
            raise ValueError(f"count must be >= 1, got {self.count}")

    def due(self, request: int, t: float, function: int, address: int) -> bool:
        if self.function is not None and function != self.function:
            return False
        if self.address is not None and address != self.address:
            return False
        if self.at_request is not None:
            return request >= self.at_request
        return t >= self.at_time_s  # type: ignore[operator]


@dataclass
class SimFixtureConfig:
    """Behaviour of the simulated fixture controller (times are simulated seconds)."""

    unit_id: int = 1
    axis_bases: dict[str, int] = field(default_factory=lambda: dict(R.DEFAULT_AXIS_BASES))
    in_position_tol_deg: float = 0.001
    settle_s: float = 0.2
    at_rate_tol_dps: float = 1e-3
    home_vel_dps: float = 20.0
    home_acc_dps2: float = 40.0
    stop_decel_dps2: float = 90.0  # STOP when the DECEL register holds 0
    quick_stop_decel_dps2: float = 360.0  # e-stop, faults, watchdog, software stop
    heartbeat_timeout_ms: int = 1000  # power-up value; the station usually writes its own
    # (low, high) degrees per axis; None: the axis turns without limit (slip rings).
    soft_limits: dict[str, tuple[float, float] | None] = field(
        default_factory=lambda: {"inner": None, "outer": None}
    )
    firmware_version: tuple[int, int] = (1, 0)
    device_id: int = R.DEVICE_ID
    map_version: int = R.MAP_VERSION
    tick_s: float = 0.005  # wall seconds between watchdog/limit checks
    ring: RingSpec | None = None  # servo ringing after every motion (station.sim.servo)
    idle_watchdog: bool = False  # the watchdog trips also when no axis moves
    watchdog: bool = True  # False: a fixture whose watchdog never trips (a defect)
    reject_registers: bool = True  # False: the minimal map, without axis +25 and +26
    exceptions: list[InjectedException] = field(default_factory=list)


class _AxisController:
    """Firmware state of one axis around its motion model."""

    def __init__(self, name: str, model: AxisModel, cfg: SimFixtureConfig) -> None:
        self.name = name
        self.model = model
        self.cfg = cfg
        self.enabled = False
        self.homed = False
        self.fault_code = 0
        self.rate_mode = False
        self.rate_dps = 0.0
        # The commanded target of the last absolute/relative/home move (None at power-up
        # and in rate mode) and whether a stop abandoned it short of arrival: IN_POSITION
        # means "standing at the commanded target", never "standing where a stop left it".
        self.target: float | None = None  # encoder degrees
        self.abandoned = False
        # Homing goes to the nearest index mark (a whole turn of the model's angle) and
        # zeroes the encoder there: encoder angle = model angle - zero. Whole turns leave
        # the attitude unchanged, so the physics truth needs no offset of its own.
        self.zero = 0.0
        self.homing_zero = 0.0
        self.settled_at = math.inf  # time IN_POSITION may show (motion end + settling)
        self.homing_until: float | None = None
        self.cmd_seq_ack = 0
        self.reject_seq = 0
        self.reject_code = 0
        self.ring = model if isinstance(model, RingingAxis) else None
        self.executed = 0  # commands acted on (CONTROL rising edges), for tests

    def limits(self) -> tuple[float, float] | None:
        return self.cfg.soft_limits.get(self.name)

    def limit_bits(self, pos: float) -> StatusBit:
        lim = self.limits()
        bits = StatusBit(0)
        if lim is not None:
            if pos >= lim[1]:
                bits |= StatusBit.LIMIT_POS
            if pos <= lim[0]:
                bits |= StatusBit.LIMIT_NEG
        return bits

    def halt(self, t: float, decel: float) -> None:
        """Stop moving (any mode); a target not reached yet is abandoned."""
        if self.model.state(t).moving:
            self.abandoned = True
            end = self.model.stop(t, decel)
            self.settled_at = end + self.cfg.settle_s
        self.rate_mode = False
        self.homing_until = None

    def trip(self, t: float, code: int) -> None:
        """A fault: quick stop, drive disabled, code latched until FAULT_RESET."""
        if self.model.state(t).moving:
            self.halt(t, self.cfg.quick_stop_decel_dps2)
        self.fault_code = code
        self.enabled = False

    def status(self, t: float, estop: bool) -> tuple[int, float, float, float]:
        """(STATUS word, ACT_POS, ACT_VEL, POS_ERR) at time t."""
        st = self.model.state(t)
        pos = st.pos_deg - self.zero
        bits = self.limit_bits(pos)
        if not self.fault_code and not estop:
            bits |= StatusBit.READY
        if self.enabled:
            bits |= StatusBit.ENABLED
        if st.moving:
            bits |= StatusBit.MOVING
        err = 0.0 if self.target is None else self.target - pos
        tol = self.cfg.in_position_tol_deg
        # In position: within the window now and for the whole settle time before (a
        # ringing axis passes through the target at every swing without being there).
        if (
            not st.moving
            and self.target is not None
            and not self.abandoned
            and abs(err) < tol
            and t >= self.settled_at
            and (self.ring is None or self.ring.envelope(t - self.cfg.settle_s) < tol)
        ):
            bits |= StatusBit.IN_POSITION
        if self.homed:
            bits |= StatusBit.HOMED
        if self.rate_mode and abs(st.vel_dps - self.rate_dps) <= self.cfg.at_rate_tol_dps:
            bits |= StatusBit.AT_RATE
        if self.fault_code:
            bits |= StatusBit.FAULT
        if estop:
            bits |= StatusBit.ESTOP
        return int(bits), pos, st.vel_dps, err


class SimulatedFixture:
    """The fixture controller on a Modbus TCP socket. `async with SimulatedFixture(...)`."""

    def __init__(
        self,
        fixture: FixtureModel,
        time_source: Callable[[], float],
        config: SimFixtureConfig | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        serial_port: str | None = None,
        baudrate: int = 115200,
    ) -> None:
        """Modbus TCP on host:port (port 0: an ephemeral port), or Modbus RTU on the serial
        device `serial_port` when given (e.g. one end of a pseudo-terminal pair)."""
        self.cfg = config or SimFixtureConfig()
        self.now = time_source
        self.host = host
        self._port = port
        self.serial_port = serial_port
        self.baudrate = baudrate
        if self.cfg.ring is not None:
            # The servo rings for real: its model replaces the axes of the physics truth,
            # so the simulated IMU sees the ring the encoder reports.
            for name in ("inner", "outer"):
                axis = getattr(fixture, name)
                if not isinstance(axis, RingingAxis):
                    setattr(fixture, name, RingingAxis(axis, self.cfg.ring))
        self.axes = {
            "inner": _AxisController("inner", fixture.inner, self.cfg),
            "outer": _AxisController("outer", fixture.outer, self.cfg),
        }
        self.estop_pressed = False
        self.door_open = False
        self.sw_stop = False
        self.heartbeat_timeout_ms = self.cfg.heartbeat_timeout_ms
        self._heartbeat_changed_at = time_source()
        #: Fault injection: every request is answered this many wall seconds late.
        self.response_delay_s = 0.0
        self.requests = 0
        self._injected = [dataclasses.replace(e) for e in self.cfg.exceptions]
        #: (request number, function code, address, exception code) of each injected answer
        self.exceptions_sent: list[tuple[int, int, int, int]] = []
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._tick_task: asyncio.Task | None = None

    @classmethod
    def for_model(
        cls, model, config: SimFixtureConfig | None = None, host: str = "127.0.0.1",
        port: int = 0,
    ) -> SimulatedFixture:  # fmt: skip
        """The fixture of a station.sim.physics.PhysicsModel, commanding its axes at
        `model.command_time()` so that IMU samples already generated never change."""
        return cls(model.fixture, model.command_time, config, host=host, port=port)

    # -- life cycle ------------------------------------------------------------------------

    async def start(self) -> SimulatedFixture:
        if self.serial_port is None:
            self._server = ModbusTcpServer(self._device(), address=(self.host, self._port))
        else:
            self._server = ModbusSerialServer(
                self._device(), port=self.serial_port, framer=FramerType.RTU,
                baudrate=self.baudrate,
            )  # fmt: skip
        await self._server.serve_forever(background=True)
        self._tick_task = asyncio.get_running_loop().create_task(
            self._tick_loop(), name="sim-fixture-tick"
        )
        return self

    async def stop(self) -> None:
        """Shut the server down (to a client: the controller died)."""
        if self._tick_task is not None:
            self._tick_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._tick_task
            self._tick_task = None
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    async def __aenter__(self) -> SimulatedFixture:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def port(self) -> int:
        """The TCP port listened on (the ephemeral one when constructed with port=0)."""
        if self._server is None or self._server.transport is None:
            raise RuntimeError("the simulated fixture is not running")
        if self.serial_port is not None:
            raise RuntimeError(f"the simulated fixture is on {self.serial_port}, not TCP")
        return self._server.transport.sockets[0].getsockname()[1]

    def drop_connections(self) -> None:
        """Close every client connection (the server keeps listening)."""
        if self._server is not None:
            for conn in list(self._server.active_connections.values()):
                conn.close()

    # -- fault injection -------------------------------------------------------------------

    def inject_fault(self, axis: str, code: int) -> None:
        self.axes[axis].trip(self.now(), code)

    def inject_exception(self, code: int = 4, **when: object) -> None:
        """Answer exception `code` to a coming request (see InjectedException); without
        `at_request`/`at_time_s`, to the next request."""
        if "at_request" not in when and "at_time_s" not in when:
            when["at_request"] = self.requests + 1
        self._injected.append(InjectedException(code, **when))  # type: ignore[arg-type]

    def _take_injected(self, t: float, function: int, address: int) -> InjectedException | None:
        for inj in self._injected:
            if inj.due(self.requests, t, function, address):
                inj.count -= 1
                if inj.count == 0:
                    self._injected.remove(inj)
                return inj
        return None

    def set_estop(self, pressed: bool, door_open: bool = False) -> None:
        """The hard-wired e-stop input: quick stop and disable; moving axes latch fault 31."""
        self.estop_pressed, self.door_open = pressed, door_open
        if pressed or door_open:
            t = self.now()
            for ax in self.axes.values():
                if ax.model.state(t).moving:
                    ax.trip(t, R.FAULT_ESTOP)
                ax.enabled = False

    @property
    def estop_active(self) -> bool:
        return self.estop_pressed or self.door_open

    # -- device ----------------------------------------------------------------------------

    def _device(self) -> SimDevice:
        blocks = []
        last = AxisReg.CMD_REJECT_CODE if self.cfg.reject_registers else AxisReg.CMD_SEQ_ACK
        for base in self.cfg.axis_bases.values():
            blocks.append(SimData(base, count=AxisReg.STATUS, datatype=DataType.REGISTERS))
            blocks.append(
                SimData(
                    base + AxisReg.STATUS,
                    count=last + 1 - AxisReg.STATUS,
                    datatype=DataType.REGISTERS,
                    readonly=True,
                )
            )
        g = R.GLOBAL_BASE
        blocks.append(SimData(g, count=1, datatype=DataType.REGISTERS, readonly=True))
        blocks.append(SimData(g + 1, count=3, datatype=DataType.REGISTERS))
        blocks.append(SimData(g + 4, count=3, datatype=DataType.REGISTERS, readonly=True))
        return SimDevice(id=self.cfg.unit_id, simdata=blocks, action=self._action)

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        self.requests += 1
        injected = self._take_injected(self.now(), function_code, address)
        delay = self.response_delay_s + (injected.delay_s if injected else 0.0)
        if delay > 0:
            await asyncio.sleep(delay)
        if injected is not None and injected.delay_s > 0:
            injected = None  # a late answer, not an exception
        t = self.now()
        self._update(t)
        if injected is not None and not injected.acted:
            return self._answer_exception(injected, function_code, address)
        if set_values is not None:
            values = [int(v) for v in set_values]
            self._on_write(t, start_address, address, values, registers)
        self._render(t, start_address, registers)
        if injected is not None:
            return self._answer_exception(injected, function_code, address)
        return None

    def _answer_exception(self, inj: InjectedException, function_code: int, address: int):
        self.exceptions_sent.append((self.requests, function_code, address, inj.code))
        return ExcCodes(inj.code)

    # -- firmware --------------------------------------------------------------------------

    def _on_write(
        self, t: float, start: int, address: int, values: list[int], regs: list[int]
    ) -> None:
        # The registers as they will be once this write lands.
        new = list(regs)
        new[address - start : address - start + len(values)] = values
        written = range(address, address + len(values))

        def changed(a: int) -> bool:
            return a in written and new[a - start] != regs[a - start]

        hb = R.global_address(GlobalReg.HEARTBEAT)
        if changed(hb):
            self._heartbeat_changed_at = t
        to = R.global_address(GlobalReg.HEARTBEAT_TIMEOUT_MS)
        if to in written:
            self.heartbeat_timeout_ms = new[to - start]
            self._heartbeat_changed_at = t  # a new timeout restarts the watchdog timer
        sw = R.global_address(GlobalReg.SW_STOP)
        if sw in written:
            self.sw_stop = bool(new[sw - start])
            if self.sw_stop:
                for ax in self.axes.values():
                    if ax.model.state(t).moving:
                        ax.halt(t, self.cfg.quick_stop_decel_dps2)
        for name, base in self.cfg.axis_bases.items():
            control = base + AxisReg.CONTROL
            if control in written:
                edges = new[control - start] & ~regs[control - start]
                if edges:
                    self._on_control(t, self.axes[name], ControlBit(edges), base - start, new)

    def _on_control(
        self, t: float, ax: _AxisController, edges: ControlBit, off: int, new: list[int]
    ) -> None:
        seq = new[off + AxisReg.CMD_SEQ]
        # Several bits in one edge are handled in a safe order; STOP always wins over START.
        reject = 0
        for bit in (
            ControlBit.FAULT_RESET, ControlBit.ENABLE, ControlBit.STOP, ControlBit.HOME,
            ControlBit.START,
        ):  # fmt: skip
            if not edges & bit:
                continue
            if bit == ControlBit.START and edges & ControlBit.STOP:
                continue
            reject = self._execute(t, ax, bit, off, new) or reject
        ax.executed += 1
        if reject:
            ax.reject_seq, ax.reject_code = seq, reject
        else:
            ax.cmd_seq_ack = seq

    def _refusal(self, ax: _AxisController) -> int:
        """Why this axis may not start a motion now (0: it may)."""
        if self.estop_active:
            return R.REJECT_ESTOP
        if ax.fault_code:
            return R.REJECT_FAULTED
        if self.sw_stop:
            return R.REJECT_SW_STOP
        if not ax.enabled:
            return R.REJECT_NOT_ENABLED
        return 0

    def _execute(
        self, t: float, ax: _AxisController, bit: ControlBit, off: int, new: list[int]
    ) -> int:
        """Carry out one command bit; returns a reject code or 0."""
        if bit == ControlBit.STOP:
            decel = _f32(new, off + AxisReg.DECEL)
            ax.halt(t, decel if math.isfinite(decel) and decel > 0 else self.cfg.stop_decel_dps2)
            return 0
        if bit == ControlBit.FAULT_RESET:
            if self.estop_active:
                return R.REJECT_ESTOP
            ax.fault_code = 0
            return 0
        if bit == ControlBit.ENABLE:
            if self.estop_active:
                return R.REJECT_ESTOP
            if ax.fault_code:
                return R.REJECT_FAULTED
            ax.enabled = True
            return 0
        if refusal := self._refusal(ax):
            return refusal
        if bit == ControlBit.HOME:
            ax.homed = False
            ax.rate_mode = False
            index = 360.0 * round(ax.model.state(t).pos_deg / 360.0)
            end = ax.model.move_absolute(
                t, index, self.cfg.home_vel_dps, self.cfg.home_acc_dps2
            )
            ax.homing_until, ax.homing_zero = end, index
            ax.target, ax.abandoned = index - ax.zero, False
            ax.settled_at = end + self.cfg.settle_s
            return 0
        return self._start(t, ax, off, new)

    def _start(self, t: float, ax: _AxisController, off: int, new: list[int]) -> int:
        mode = new[off + AxisReg.MODE]
        pos = _f32(new, off + AxisReg.TARGET_POS)
        vel = _f32(new, off + AxisReg.TARGET_VEL)
        acc = _f32(new, off + AxisReg.ACCEL)
        dec = _f32(new, off + AxisReg.DECEL)
        if mode not in (Mode.ABSOLUTE, Mode.RELATIVE, Mode.RATE):
            return R.REJECT_BAD_MODE
        if not all(math.isfinite(x) for x in (pos, vel, acc, dec)) or not acc > 0:
            return R.REJECT_BAD_MOTION
        st = ax.model.state(t)
        lim = ax.limits()
        if mode == Mode.RATE:
            limit = ax.limit_bits(st.pos_deg - ax.zero)
            into_pos = vel > 0 and limit & StatusBit.LIMIT_POS
            into_neg = vel < 0 and limit & StatusBit.LIMIT_NEG
            if into_pos or into_neg:
                return R.REJECT_OUTSIDE_LIMITS
            ax.model.run_at_rate(t, vel, acc)
            ax.rate_mode, ax.rate_dps = True, vel
            ax.target, ax.abandoned = None, False
            ax.settled_at = math.inf
            ax.homing_until = None
            return 0
        if not vel > 0:
            return R.REJECT_BAD_MOTION
        if mode == Mode.ABSOLUTE:
            if not ax.homed:
                return R.REJECT_NOT_HOMED
            target = pos
        else:  # relative to the commanded target, so repeated moves do not drift
            standing_at_target = ax.target is not None and not ax.abandoned
            target = (ax.target if standing_at_target else st.pos_deg - ax.zero) + pos
        if lim is not None and not lim[0] <= target <= lim[1]:
            return R.REJECT_OUTSIDE_LIMITS
        end = ax.model.move_absolute(t, target + ax.zero, vel, acc, dec if dec > 0 else None)
        ax.rate_mode = False
        ax.homing_until = None
        ax.target, ax.abandoned = target, False
        ax.settled_at = end + self.cfg.settle_s
        return 0

    def _update(self, t: float) -> None:
        """What the controller does by itself: homing done, soft limits, watchdog."""
        for ax in self.axes.values():
            if ax.homing_until is not None and t >= ax.homing_until:
                ax.homing_until = None
                ax.homed = True
                ax.zero = ax.homing_zero
                ax.target = 0.0
            lim = ax.limits()
            if lim is not None and not ax.fault_code:
                st = ax.model.state(t)
                pos = st.pos_deg - ax.zero
                if st.moving and st.vel_dps > 0 and pos >= lim[1]:
                    ax.trip(t, R.FAULT_SOFT_LIMIT_POS)
                elif st.moving and st.vel_dps < 0 and pos <= lim[0]:
                    ax.trip(t, R.FAULT_SOFT_LIMIT_NEG)
        timeout_s = self.heartbeat_timeout_ms / 1000.0
        if self.cfg.watchdog and timeout_s > 0 and t - self._heartbeat_changed_at > timeout_s:
            moving = [ax for ax in self.axes.values() if ax.model.state(t).moving]
            if moving or self.cfg.idle_watchdog:
                # The station is gone: stop both axes and say why.
                for ax in self.axes.values():
                    if ax.fault_code != R.FAULT_HEARTBEAT_LOST:
                        ax.trip(t, R.FAULT_HEARTBEAT_LOST)

    async def _tick_loop(self) -> None:
        while True:
            self._update(self.now())
            await asyncio.sleep(self.cfg.tick_s)

    def _render(self, t: float, start: int, regs: list[int]) -> None:
        for name, base in self.cfg.axis_bases.items():
            ax = self.axes[name]
            word, pos, vel, err = ax.status(t, self.estop_active)
            o = base - start
            regs[o + AxisReg.STATUS] = word
            regs[o + AxisReg.FAULT_CODE] = ax.fault_code
            regs[o + AxisReg.ACT_POS : o + AxisReg.ACT_POS + 2] = R.f32_to_regs(pos)
            regs[o + AxisReg.ACT_VEL : o + AxisReg.ACT_VEL + 2] = R.f32_to_regs(vel)
            regs[o + AxisReg.POS_ERR : o + AxisReg.POS_ERR + 2] = R.f32_to_regs(err)
            regs[o + AxisReg.CMD_SEQ_ACK] = ax.cmd_seq_ack
            if self.cfg.reject_registers:
                regs[o + AxisReg.CMD_REJECT_SEQ] = ax.reject_seq
                regs[o + AxisReg.CMD_REJECT_CODE] = ax.reject_code
        g = R.GLOBAL_BASE - start
        estop = (R.EstopBit.ESTOP_PRESSED if self.estop_pressed else 0) | (
            R.EstopBit.DOOR_OPEN if self.door_open else 0
        )
        regs[g + GlobalReg.ESTOP_STATUS] = int(estop)
        regs[g + GlobalReg.SW_STOP] = int(self.sw_stop)
        regs[g + GlobalReg.HEARTBEAT_TIMEOUT_MS] = self.heartbeat_timeout_ms
        regs[g + GlobalReg.DEVICE_ID] = self.cfg.device_id
        major, minor = self.cfg.firmware_version
        regs[g + GlobalReg.FIRMWARE_VERSION] = (major << 8) | minor
        regs[g + GlobalReg.MAP_VERSION] = self.cfg.map_version


def _f32(regs: list[int], i: int) -> float:
    return R.regs_to_f32(regs[i], regs[i + 1])

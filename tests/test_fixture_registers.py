"""Register map v1 as data, float encoding, settings validation and operator messages."""

from __future__ import annotations

import math

import pytest
from pymodbus.client import ModbusTcpClient

from station.fixture import registers as R
from station.fixture.errors import FixtureCommandRejected, FixtureEstop, FixtureFault
from station.fixture.settings import FixtureSettings, FixtureSettingsError


@pytest.mark.parametrize("value", [0.0, 1.0, -90.0, 359.99, 3600.123, 1e-7, -0.0])
def test_float_encoding_matches_pymodbus_big_endian(value):
    regs = R.f32_to_regs(value)
    dt = ModbusTcpClient.DATATYPE.FLOAT32
    assert regs == ModbusTcpClient.convert_to_registers(value, dt, word_order="big")
    back = R.regs_to_f32(*regs)
    assert back == ModbusTcpClient.convert_from_registers(regs, dt, word_order="big")
    assert math.isclose(back, value, rel_tol=1e-7, abs_tol=1e-12)


def test_known_float_words():
    # 1.0f = 0x3F800000: high word first
    assert R.f32_to_regs(1.0) == [0x3F80, 0x0000]
    assert R.regs_to_f32(0x42B4, 0x0000) == 90.0


def test_map_layout_fits_and_does_not_overlap():
    assert R.AxisReg.TARGET_VEL == R.AxisReg.TARGET_POS + 2  # floats take two registers
    assert R.AxisReg.CMD_SEQ == 10 and R.AxisReg.STATUS == 16 and R.AxisReg.CMD_SEQ_ACK == 24
    span = R.AxisReg.CMD_REJECT_CODE + 1
    inner, outer = R.DEFAULT_AXIS_BASES["inner"], R.DEFAULT_AXIS_BASES["outer"]
    assert inner + span <= outer and outer + span <= R.GLOBAL_BASE
    assert [int(b) for b in R.StatusBit] == [1 << i for i in range(10)]


def test_fault_texts_give_an_action():
    for code, (what, todo) in R.FAULT_TEXT.items():
        assert what and todo, code
    assert str(FixtureFault("outer", 12)) == (
        "outer axis fault 12: following error; press reset on the fixture, then retry"
    )
    assert "unknown fault code 77" in str(FixtureFault("inner", 77))
    assert str(FixtureCommandRejected("inner", "home", R.REJECT_NOT_ENABLED)) == (
        "inner axis refused home: axis not enabled; enable the fixture first"
    )
    assert "door open" in str(FixtureEstop(pressed=False, door_open=True))


def test_settings_defaults_and_from_dict():
    s = FixtureSettings.from_dict({"host": "127.0.0.1", "port": 5020, "request_timeout_s": 1})
    assert s.port == 5020 and s.request_timeout_s == 1.0 and s.transport == "tcp"
    assert s.base("outer") == 0x040
    rtu = FixtureSettings.from_dict({"transport": "rtu", "serial_port": "/dev/ttyUSB0"})
    assert rtu.baudrate == 115200


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"prot": 502}, "unknown fixture setting(s) prot"),
        ({"port": "502"}, "'port' must be an integer"),
        ({"port": True}, "'port' must be an integer"),
        ({"port": 70000}, "'port' must be 1..65535"),
        ({"transport": "udp"}, "'transport' must be 'tcp' or 'rtu'"),
        ({"transport": "rtu"}, "'serial_port' must name the serial device"),
        ({"parity": "X"}, "'parity' must be 'N', 'E' or 'O'"),
        ({"request_timeout_s": 0}, "'request_timeout_s' must be > 0"),
        ({"heartbeat_timeout_ms": 70000}, "'heartbeat_timeout_ms' must be 0..65535"),
        ({"axis_bases": {"inner": 0}}, "'axis_bases' must give exactly 'inner' and 'outer'"),
        ({"axis_bases": {"inner": 0, "outer": 20}}, "at least 27 registers apart"),
        ({"axis_bases": {"inner": 0, "outer": 0xF0}}, "must not overlap the global block"),
    ],
)
def test_settings_errors_name_the_setting(data, message):
    with pytest.raises(FixtureSettingsError) as e:
        FixtureSettings.from_dict(data)
    assert message in str(e.value)

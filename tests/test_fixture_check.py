"""`srt-station fixture check` and the latched watchdog fault in the `fixture` commands.

The simulated fixture runs in a thread with its own event loop (real Modbus TCP on
loopback), at SPEED times real time; the watchdog counts fixture time, so the check runs
with a heartbeat timeout of SPEED seconds of fixture time (one wall second).
"""

from __future__ import annotations

import asyncio
import json

import pytest

from station.cli import main
from station.fixture.check import FixtureCheck
from station.fixture.settings import FixtureSettings
from station.sim.fixture_server import SimFixtureConfig
from station.sim.servo import RingSpec
from tests.threaded_fixture import threaded_fixture

pytestmark = pytest.mark.timeout(90)

SPEED = 4.0
HB_MS = int(SPEED * 1000)
ALL_ITEMS = list(FixtureCheck.ITEMS)


def sim_fixture(cfg: SimFixtureConfig | None = None, speed: float = SPEED):
    return threaded_fixture(cfg, speed, inner_deg=3.0, outer_deg=-2.0)


def check(port: int, hb_ms: int = HB_MS) -> dict[str, tuple[str, str, str]]:
    s = FixtureSettings.from_dict({"port": port, "heartbeat_timeout_ms": hb_ms,
                                   "heartbeat_period_s": 0.05, "poll_interval_s": 0.01,
                                   "request_timeout_s": 0.5})
    report = asyncio.run(FixtureCheck(s, step_deg=2.0, vel_dps=10.0, acc_dps2=40.0).run())
    assert [i.item for i in report.items] == ALL_ITEMS
    return {i.item: (i.verdict, i.detail, i.advice) for i in report.items}


def test_check_passes_every_item_against_the_simulator_with_real_behaviours():
    cfg = SimFixtureConfig(ring=RingSpec(0.025, 2.0, 0.1), idle_watchdog=True)
    with sim_fixture(cfg) as port:
        got = check(port)
    failed = {k: v for k, v in got.items() if v[0] != "PASS"}
    assert not failed, failed
    assert "tripped" in got["heartbeat/watchdog"][1]
    assert "a repeated CONTROL write did nothing" in got["CMD_SEQ handshake"][1]


def test_check_names_a_wrong_map_version_and_stops():
    with sim_fixture(SimFixtureConfig(map_version=2)) as port:
        got = check(port)
    assert got["link"][0] == got["identity"][0] == "PASS"
    verdict, detail, advice = got["map version"]
    assert verdict == "FAIL" and "MAP_VERSION (0x106) reads 2" in detail
    assert "set MAP_VERSION to 1" in advice and "docs/fixture-register-map.md" in advice
    rest = ALL_ITEMS[ALL_ITEMS.index("map version") + 1:]
    assert all(got[i][0] == "SKIP" and "'map version' failed" in got[i][2] for i in rest)


def test_check_names_missing_reject_registers():
    with sim_fixture(SimFixtureConfig(reject_registers=False)) as port:
        got = check(port)
    failed = sorted(k for k, v in got.items() if v[0] != "PASS")
    assert failed == ["reject path", "reject registers"], got
    assert "implement +25 CMD_REJECT_SEQ and +26 CMD_REJECT_CODE" in got["reject registers"][2]
    assert "absent on inner and outer" in got["reject registers"][1]


def test_check_names_a_watchdog_that_never_trips():
    # Half a wall second of timeout (ten heartbeat periods): the check waits 1.25 s.
    with sim_fixture(SimFixtureConfig(watchdog=False)) as port:
        got = check(port, hb_ms=HB_MS // 2)
    failed = [k for k, v in got.items() if v[0] != "PASS"]
    assert failed == ["heartbeat/watchdog"], got
    _, detail, advice = got["heartbeat/watchdog"]
    assert "no fault 30" in detail and "implement the watchdog" in advice


def test_check_cli_exit_codes_and_json(capsys):
    with sim_fixture(SimFixtureConfig(map_version=3)) as port:
        code = main(["fixture", "check", "--port", str(port), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["verdict"] == "FAIL"
    assert [i["item"] for i in out["items"] if i["verdict"] == "FAIL"] == ["map version"]
    assert out["items"][2]["advice"].startswith("set MAP_VERSION to 1")
    with sim_fixture() as port:
        code = main(["fixture", "check", "--port", str(port), "--deg", "2", "--vel", "10",
                     "--heartbeat-timeout-ms", str(HB_MS)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "PASS  home" in text and text.strip().endswith(
        f"verdict: PASS (all {len(ALL_ITEMS)} items conform to register map v1)")


def test_check_of_nothing_listening_fails_at_the_link(capsys):
    with sim_fixture() as port:
        pass  # stopped: nothing listens there now
    code = main(["fixture", "check", "--port", str(port)])
    text = capsys.readouterr().out
    assert code == 1 and "FAIL  link" in text and "cannot reach" in text
    assert "SKIP  identity" in text


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_a_watchdog_fault_latched_by_an_earlier_session_is_explained_and_cleared(capsys):
    # An idle watchdog trips once a session ends; the next command must not fail on it.
    speed = 50.0
    hb = ["--heartbeat-timeout-ms", "50000"]
    with sim_fixture(SimFixtureConfig(idle_watchdog=True), speed=speed) as port:
        p = ["--port", str(port)]
        code, _, err = run_cli(capsys, "fixture", "home", *p, *hb)
        assert code == 0, err
        # 50 s of fixture time without heartbeat is one wall second at speed 50.
        deadline = asyncio.run(_wait_for_trip(port))
        assert deadline, "the idle watchdog never tripped"
        code, out, err = run_cli(capsys, "fixture", "status", *p)
        assert code == 0, err
        assert "fault 30: heartbeat lost" in out
        assert "watchdog: fault 30 (heartbeat lost) latched on inner and outer" in out
        assert "`fixture home`, `fixture move` or `fixture reset` clear it" in out
        code, out, err = run_cli(capsys, "fixture", "move", "--axis", "outer", "--deg", "30",
                                 "--vel", "60", *p, *hb)
        assert code == 0, err
        assert "had fault 30 (heartbeat lost) latched" in err and "clearing it" in err
        assert "IN_POSITION" in out and "watchdog:" not in out
        code, out, err = run_cli(capsys, "fixture", "status", "--json", *p)
        st = json.loads(out)
        assert abs(st["outer"]["act_pos_deg"] - 30.0) < 0.01


async def _wait_for_trip(port: int) -> bool:
    from station.fixture.client import ModbusFixture

    fx = ModbusFixture(FixtureSettings(port=port))
    for _ in range(100):
        await fx.connect(observe_only=True)
        try:
            if (await fx.status()).watchdog_tripped:
                return True
        finally:
            await fx.close()
        await asyncio.sleep(0.05)
    return False

"""The operator panel of a fixture with several slots (issue 13), in headless Chromium:
one serial scanned per occupied slot, a row of sequence tiles per slot while the run
goes on, and one PASS/FAIL per unit at the end, each row linking its unit's run page."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from station.store import open_database
from station.store import runs as store_runs
from tests.browser import CHROMIUM, chromium_browser, login, shot  # noqa: F401 (fixture)
from tests.web_live import start_live_station

pytestmark = [pytest.mark.browser, pytest.mark.slow, pytest.mark.timeout(240)]

pytest.importorskip("playwright.sync_api")


@pytest.fixture(scope="module")
def live(tmp_path_factory, users_template):
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (make chromium)")
    path = tmp_path_factory.mktemp("browser-slots") / "station.db"
    shutil.copyfile(users_template, path)  # the three users (tests/users.py)
    db = open_database(path)
    # 200 Hz: three units at speed 10 are a fifth of the 1 kHz CPU on a shared machine.
    # Not faster: at speed 20 on a machine loaded several times over the run took longer
    # (85 s against 49 s), each wall second of the loaded station's reactions being 20 s
    # of rest on the IMU clock.
    station = start_live_station(db, path, slots=3, speed=10.0)
    yield station
    station.close()
    db.close()
    assert not station.errors, station.errors


def test_operator_scans_a_serial_per_slot_and_sees_a_row_and_result_per_unit(browser, live):
    context, page = login(browser, live, "olga")
    assert page.eval_on_selector_all("input[name=serial]", "xs => xs.length") == 3
    # Slot 2 stays empty; the same unit in two slots is refused.
    page.fill("#serial-input-1", "SN-1001")
    page.fill("#serial-input-3", "SN-1001")
    page.keyboard.press("Enter")
    page.wait_for_selector("#serial-error")
    assert "two slots" in page.inner_text("#serial-error")
    page.fill("#serial-input-3", "SN-1003")
    page.keyboard.press("Enter")
    page.wait_for_selector("#start:focus")
    assert page.inner_text("#confirm-slots").split("\n") == [
        "slot 1: SN-1001", "slot 2: empty", "slot 3: SN-1003"]
    page.keyboard.press("Enter")
    page.wait_for_selector("#slot-rows .slot-row .tile", timeout=30_000)
    shot(page, "operator-slots-running")
    assert page.eval_on_selector_all(".slot-row", "rs => rs.map(r => r.dataset.slot)") == [
        "1", "3"]
    # Live by server-sent events; polled from here (the pages' CSP forbids eval).
    for _ in range(1800):
        if len(page.query_selector_all(".slot-row [data-outcome]")) == 2:
            break
        page.wait_for_timeout(100)
    shot(page, "operator-slots-result")
    outcomes = page.eval_on_selector_all(".slot-row [data-outcome]",
                                         "xs => xs.map(x => x.dataset.outcome)")
    assert outcomes == ["PASS", "PASS"], page.inner_text("#slot-rows")
    for slot in (1, 3):
        states = page.eval_on_selector_all(f"#tiles-{slot} .tile",
                                           "ts => ts.map(t => t.dataset.state)")
        assert len(states) == 17 and set(states) <= {"done", "repeated"}
    links = page.eval_on_selector_all(".slot-row a", "as => as.map(a => a.getAttribute('href'))")
    runs = [store_runs.get_run(live.db, int(h.rsplit("/", 1)[1])) for h in links]
    assert [(r["serial"], r["slot"]) for r in runs] == [("SN-1001", 1), ("SN-1003", 3)]
    assert runs[0]["fixture_run_id"] == runs[1]["fixture_run_id"]
    assert page.console_errors == [] or all("422" in e for e in page.console_errors)
    context.close()

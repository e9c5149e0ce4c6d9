"""The web station in Debian's headless Chromium, against uvicorn on loopback and the
simulated fixture and IMU at high speed: the operator's run from login to PASS, the
engineer's review of that run, role and CSRF refusals. Screenshots go to tests/artifacts/
(tests/browser.py).
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from station.recording import load_recording
from station.runner.sim import DEFAULT_SITE
from station.store import open_database
from station.store import runs as store_runs
from tests.browser import CHROMIUM, chromium_browser, login, shot  # noqa: F401 (fixture)
from tests.web_live import SAMPLE_RATE_HZ, short_profile, start_live_station

pytestmark = [pytest.mark.browser, pytest.mark.slow]

pytest.importorskip("playwright.sync_api")

SERIAL = "SN-4711"
INTERRUPTED_SERIAL = "SN-4700"


@pytest.fixture(scope="module")
def live(tmp_path_factory, users_template):
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (make chromium)")
    path = tmp_path_factory.mktemp("browser") / "station.db"
    shutil.copyfile(users_template, path)  # the three users (tests/users.py)
    db = open_database(path)
    # A run left 'running' by a "crash": the station finds it interrupted at start.
    profile = short_profile()
    with db.write() as conn:
        store_runs.create_run(conn, store_runs.NewRun(
            serial=INTERRUPTED_SERIAL, model=None, station_name="sim-station",
            site=DEFAULT_SITE, operator="olga", profile_name=profile.name,
            profile_version=profile.version, profile=profile.as_dict(),
            profile_sha256=profile.sha256(), sample_rate_hz=SAMPLE_RATE_HZ, software_version="test",
            config_hash="0" * 64))
    # Speed 10: the operator's test records the tile states it sees, polled every 0.1 s.
    station = start_live_station(db, path, speed=10.0)
    yield station
    station.close()
    db.close()
    assert not station.errors, station.errors


def test_operator_runs_a_unit_to_pass_with_the_keyboard(browser, live):
    context, page = login(browser, live, "olga")
    shot(page, "operator-idle")
    # A malformed serial is refused with a clear message.
    page.keyboard.type("bad serial!")
    page.keyboard.press("Enter")
    page.wait_for_selector("#serial-error")
    assert "not a valid serial number" in page.inner_text("#serial-error")
    # A barcode scanner types the serial and Enter; the prompt comes; Enter starts.
    page.fill("#serial-input", "")
    page.keyboard.type(SERIAL)
    page.keyboard.press("Enter")
    page.wait_for_selector("#start:focus")
    assert "close the cover" in page.inner_text("#panel")
    shot(page, "operator-confirm")
    page.keyboard.press("Enter")
    page.wait_for_selector("#tiles .tile", timeout=20_000)
    # Tiles change state live (server-sent events): record every state seen.
    seen: set[str] = set()
    shot_taken = False
    for _ in range(600):
        states = page.eval_on_selector_all("#tiles .tile", "ts => ts.map(t => t.dataset.state)")
        seen.update(states)
        if not shot_taken and "done" in states:
            shot(page, "operator-running")
            shot_taken = True
        if page.query_selector("#result"):
            break
        page.wait_for_timeout(100)
    page.wait_for_selector("#result", timeout=60_000)
    shot(page, "operator-result")
    result = page.inner_text("#result")
    reasons = page.inner_text("#reasons") if page.query_selector("#reasons") else ""
    assert result == "PASS", reasons
    assert {"moving", "done"} <= seen, seen
    assert seen & {"averaging", "rotating", "settling"}, seen
    tiles = page.eval_on_selector_all("#tiles .tile", "ts => ts.map(t => t.dataset.state)")
    assert len(tiles) == 17 and set(tiles) <= {"done", "repeated"}
    # The next unit: Enter on the focused button brings back the serial field.
    page.keyboard.press("Enter")
    page.wait_for_selector("#serial-input")
    # 422 answers (the refused serial) are logged by Chromium as failed loads; nothing else.
    assert [e for e in page.console_errors if "422" not in e] == []
    audit = live.db.query("SELECT action FROM audit_log WHERE username = 'olga'")
    assert "run.start" in [r["action"] for r in audit]
    context.close()


def test_operator_aborts_with_confirmation(browser, live):
    context, page = login(browser, live, "olga")
    page.wait_for_selector("#next-unit:focus")  # the last run's result, until dismissed
    page.keyboard.press("Enter")
    page.wait_for_selector("#serial-input:focus")
    page.keyboard.type("SN-4712")
    page.keyboard.press("Enter")
    page.wait_for_selector("#start:focus")  # htmx focuses [autofocus] after the swap
    page.keyboard.press("Enter")
    page.wait_for_selector("#abort-open, #errors.flash, #result", timeout=20_000)
    assert page.query_selector("#abort-open"), page.inner_text("main")
    page.focus("#abort-open")
    page.keyboard.press("Enter")
    page.wait_for_selector("#abort-dialog[open]")
    shot(page, "operator-abort-confirm")
    # "No, continue" has the focus: Enter there would keep the run going.
    assert page.evaluate("document.activeElement.textContent") == "No, continue"
    page.keyboard.press("Shift+Tab")
    assert page.evaluate("document.activeElement.id") == "abort-confirm"
    page.keyboard.press("Enter")
    page.wait_for_selector("#result", timeout=30_000)
    assert page.inner_text("#result") == "ABORTED"
    run = live.db.query_one("SELECT r.status, r.aborted_by FROM runs r JOIN units u"
                            " ON u.id = r.unit_id WHERE u.serial = 'SN-4712'")
    assert run["status"] == "aborted" and run["aborted_by"] == "olga"
    actions = [r["action"] for r in live.db.query(
        "SELECT action FROM audit_log WHERE username = 'olga'")]
    assert "run.abort" in actions
    context.close()


def test_estop_aborts_the_run_and_the_panel_says_what_to_do(browser, live):
    context, page = login(browser, live, "olga")
    page.goto(live.url + "/?new=1")
    page.wait_for_selector("#serial-input:focus")
    page.keyboard.type("SN-4714")
    page.keyboard.press("Enter")
    page.wait_for_selector("#start:focus")
    page.keyboard.press("Enter")
    page.wait_for_selector('#tiles .tile[data-state="done"]', timeout=30_000)
    fixture = live.station.sim.fixture_server
    live.loop.call_soon_threadsafe(fixture.set_estop, True)
    try:
        page.wait_for_selector("#result", timeout=30_000)
        assert page.inner_text("#result") == "ABORTED"
        assert page.inner_text("#reasons").strip()
        assert "Check the fixture" in page.inner_text(".instructions")
        shot(page, "operator-estop")
        run = live.db.query_one("SELECT r.aborted_by FROM runs r JOIN units u"
                                " ON u.id = r.unit_id WHERE u.serial = 'SN-4714'")
        assert run["aborted_by"] == "estop"
    finally:
        live.loop.call_soon_threadsafe(fixture.set_estop, False)
    context.close()


def test_operator_cannot_reach_engineer_or_admin_pages(browser, live):
    context, page = login(browser, live, "olga")
    for path in ("/units", "/trends", "/admin/users", "/admin/audit"):
        response = page.goto(live.url + path)
        assert response.status == 403, path
        assert "Not allowed" in page.inner_text("h1")
    shot(page, "operator-forbidden")
    assert page.query_selector('a[href="/units"]') is None  # not even offered
    context.close()


def test_engineer_reviews_the_run(browser, live, tmp_path):
    run = live.db.query_one("SELECT r.id FROM runs r JOIN units u ON u.id = r.unit_id "
                            "WHERE u.serial = ? ORDER BY r.id DESC", (SERIAL,))
    assert run is not None, "the operator test's run is missing"
    context, page = login(browser, live, "erik")
    page.goto(live.url + "/units")
    page.fill("#q-serial", SERIAL[:4])
    page.wait_for_selector(f"#units-table >> text={SERIAL}")
    shot(page, "engineer-units")
    page.click(f"#units-table >> text={SERIAL}")
    page.wait_for_selector(f'a[href="/runs/{run["id"]}"]')
    shot(page, "engineer-unit-history")
    page.click(f'a[href="/runs/{run["id"]}"]')
    page.wait_for_selector("#coefficients")
    assert page.inner_text("#run-outcome") == "PASS"
    rows = page.query_selector_all("#coefficients tbody tr")
    assert len(rows) == 24
    first = [c.inner_text() for c in rows[0].query_selector_all("td")]
    assert first[0] == "kxx" and first[6] == "ppm" and first[7] == "PASS"
    assert float(first[2]) != 0.0 and float(first[3]) > 0.0
    # Plots: uPlot draws into canvases; a drawn canvas has many non-background pixels.
    page.wait_for_selector("#residual-chart canvas")
    page.wait_for_selector(".plots canvas", timeout=20_000)
    inked = page.evaluate("""() => [...document.querySelectorAll('canvas')].map(c => {
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++;
        return n; })""")
    assert len(inked) >= 2 and max(inked) > 500, inked
    shot(page, "engineer-run")
    with page.expect_download() as info:
        page.click("#download-recording")
    target = tmp_path / "rec.npz"
    info.value.save_as(target)
    rec = load_recording(target)
    assert rec.serial == SERIAL and len(rec.sequences) == 17
    page.goto(live.url + f"/trends?param=kxx&serial={SERIAL}")
    page.wait_for_selector(".chart canvas")
    shot(page, "engineer-trends")
    assert page.console_errors == []
    context.close()


def test_admin_pages_and_csrf_refusal(browser, live):
    context, page = login(browser, live, "ada")
    for path, name in (("/admin/users", "admin-users"), ("/admin/profiles", "admin-profiles"),
                       ("/admin/tokens", "admin-tokens"), ("/admin/audit", "admin-audit"),
                       ("/admin/outbox", "admin-outbox")):
        response = page.goto(live.url + path)
        assert response.status == 200, path
        shot(page, name)
    page.goto(live.url + "/admin/audit")
    assert "run.start" in page.inner_text("#audit")
    # A form post without the CSRF token, with the admin's session cookie, is refused.
    response = page.request.post(live.url + "/admin/users", form={
        "username": "mallory", "role": "admin", "password": "password-x"})
    assert response.status == 403
    assert live.db.query_one("SELECT 1 FROM users WHERE username = 'mallory'") is None
    # The same post from the page's own form succeeds.
    page.goto(live.url + "/admin/users")
    page.fill('#add-user input[name="username"]', "nina")
    page.fill('#add-user input[name="password"]', "password-nina")
    page.click('#add-user button[type="submit"]')
    page.wait_for_selector("text=Created operator nina")
    context.close()


def test_login_page_screenshot_and_wrong_password(browser, live):
    context = browser.new_context()
    page = context.new_page()
    page.goto(live.url + "/login")
    shot(page, "login")
    page.fill("#username", "olga")
    page.fill("#password", "wrong-password")
    page.keyboard.press("Enter")
    page.wait_for_selector(".flash.error")
    assert re.search("Wrong user name or password", page.inner_text(".flash.error"))
    context.close()


def test_operator_resumes_an_interrupted_run(browser, live):
    context, page = login(browser, live, "olga")
    page.goto(live.url + "/?new=1")
    assert INTERRUPTED_SERIAL in page.inner_text("#panel")
    shot(page, "operator-interrupted")
    page.focus("button.resume")
    page.keyboard.press("Enter")
    page.wait_for_selector("#abort-open, #errors.flash, #result", timeout=20_000)
    page.wait_for_selector("#result", timeout=60_000)
    reasons = page.inner_text("#reasons") if page.query_selector("#reasons") else ""
    assert page.inner_text("#result") == "PASS", reasons
    run = live.db.query_one("SELECT r.status, r.resumed_count FROM runs r JOIN units u"
                            " ON u.id = r.unit_id WHERE u.serial = ?", (INTERRUPTED_SERIAL,))
    assert run["status"] == "finished" and run["resumed_count"] == 1
    actions = [r["action"] for r in live.db.query(
        "SELECT action FROM audit_log WHERE username = 'olga'")]
    assert "run.resume" in actions
    context.close()


def test_new_runs_use_the_profile_version_an_admin_saved(browser, live):
    context, page = login(browser, live, "ada")
    page.goto(live.url + "/admin/profiles?name=default")
    body = json.loads(page.input_value('textarea[name="body"]'))
    body["limits"]["groups"]["gyro_scale"]["max_abs"] = 4000
    page.fill('textarea[name="body"]', json.dumps(body))
    page.click("#save-profile")
    page.wait_for_selector("text=Saved default version 2")
    assert "v2" in page.inner_text("#active-profile")
    page.goto(live.url + "/?new=1")
    page.wait_for_selector("#serial-input:focus")
    page.keyboard.type("SN-4713")
    page.keyboard.press("Enter")
    page.wait_for_selector("#start:focus")
    page.keyboard.press("Enter")
    page.wait_for_selector("#abort-open", timeout=20_000)
    run = live.db.query_one("SELECT r.id, r.profile_version, r.profile FROM runs r JOIN units u"
                            " ON u.id = r.unit_id WHERE u.serial = 'SN-4713'")
    assert run["profile_version"] == 2
    assert json.loads(run["profile"])["limits"]["groups"]["gyro_scale"]["max_abs"] == 4000
    page.click("#abort-open")
    page.click("#abort-confirm")
    page.wait_for_selector("#result", timeout=30_000)
    context.close()

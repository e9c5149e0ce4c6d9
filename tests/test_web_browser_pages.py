"""What engineers and quality people read, in Debian's headless Chromium against uvicorn on
loopback and the simulated station: the idle operator panel following a run started
from another screen, the run page's summary and collapsing sections, the certificate
printed to PDF (at most two A4 pages, by Chromium and by the station), the unit page by
serial, and trend charts for few and for many units. Screenshots and the PDFs go to
tests/artifacts/.
"""

from __future__ import annotations

import hashlib
import io
import shutil
from pathlib import Path

import pypdf
import pytest

from station.store import open_database
from tests.browser import ARTIFACTS, CHROMIUM, chromium_browser, login, shot  # noqa: F401
from tests.stored_runs import store_judged_run
from tests.web_live import short_profile, start_live_station

pytestmark = [pytest.mark.browser, pytest.mark.slow]

pytest.importorskip("playwright.sync_api")

SERIAL = "SN-5001"


@pytest.fixture(scope="module")
def live(tmp_path_factory, users_template):
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (make chromium)")
    path = tmp_path_factory.mktemp("pages") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    # No tile timing is asserted here: the run only has to be seen running and ending.
    station = start_live_station(db, path, speed=25.0)
    yield station
    station.close()
    db.close()
    assert not station.errors, station.errors


def pages(pdf: bytes) -> int:
    return len(pypdf.PdfReader(io.BytesIO(pdf)).pages)


def run_id_of(live, serial: str) -> int:
    row = live.db.query_one("SELECT r.id FROM runs r JOIN units u ON u.id = r.unit_id"
                            " WHERE u.serial = ? ORDER BY r.id DESC", (serial,))
    assert row is not None, f"no run of {serial}: the panel test did not run it"
    return int(row["id"])


def test_idle_panel_shows_a_run_started_elsewhere_and_its_end(browser, live):
    watcher_context, watcher = login(browser, live, "olga")
    watcher.wait_for_selector("#serial-input")
    watcher.evaluate("window.__notReloaded = true")
    # An operator half-way through typing on the idle panel keeps what they typed while
    # the station stays idle (the idle stream sends nothing).
    watcher.fill("#serial-input", "SN-HALF")
    watcher.wait_for_timeout(1500)
    assert watcher.input_value("#serial-input") == "SN-HALF"
    shot(watcher, "panel-idle")
    starter_context, starter = login(browser, live, "olga")
    starter.fill("#serial-input", SERIAL)
    starter.keyboard.press("Enter")
    starter.wait_for_selector("#start:focus")
    starter.keyboard.press("Enter")
    starter.wait_for_selector("#tiles .tile", timeout=20_000)
    # The idle screen, never reloaded, shows the run another screen started ...
    watcher.wait_for_selector("#tiles .tile", timeout=15_000)
    assert watcher.inner_text("#serial") == SERIAL
    assert watcher.query_selector("#abort-open") is not None
    shot(watcher, "panel-idle-sees-run")
    # ... and its end.
    watcher.wait_for_selector("#result", timeout=90_000)
    reasons = watcher.inner_text("#reasons") if watcher.query_selector("#reasons") else ""
    assert watcher.inner_text("#result") == "PASS", reasons
    shot(watcher, "panel-idle-sees-end")
    assert watcher.evaluate("window.__notReloaded") is True
    assert watcher.console_errors == [] and starter.console_errors == []
    starter_context.close()
    watcher_context.close()


def test_run_page_summary_quality_and_collapsing_sections(browser, live):
    run_id = run_id_of(live, SERIAL)
    context, page = login(browser, live, "erik")
    page.goto(live.url + f"/runs/{run_id}")
    summary = page.inner_text("#run-summary")
    assert "PASS" in summary and "of the limit" in summary and "χ²/dof" in summary
    assert "IMU 0 samples missing, 0 CRC errors" in summary
    # Every sequence's quality: figures with marks, no raw dictionaries.
    cells = page.eval_on_selector_all("#sequences td.quality", "cs => cs.map(c => c.innerText)")
    assert len(cells) == 17 and all(("✓ ok" in c or "⚠ warning" in c) for c in cells)
    assert not any("max_rate_dps" in c for c in cells)
    page.click("#sequences tbody tr:first-child td.quality details summary")
    assert page.is_visible("#sequences tbody tr:first-child table.figures-all")
    shot(page, "run-page")
    # Sections collapse and open again.
    assert page.is_visible("#sequences")
    page.click("#section-sequences > summary")
    assert not page.is_visible("#sequences")
    shot(page, "run-page-sequences-collapsed")
    page.click("#section-sequences > summary")
    assert page.is_visible("#sequences")
    assert page.console_errors == []
    context.close()


def test_run_page_draws_the_allan_deviation_on_log_axes(browser, live):
    run_id = run_id_of(live, SERIAL)
    context, page = login(browser, live, "erik")
    page.goto(live.url + f"/runs/{run_id}")
    for chart in ("#allan-gyro-chart", "#allan-accel-chart"):
        page.wait_for_selector(f"{chart}[data-drawn] canvas")
        # Measured points, random-walk lines and floors per axis: all nine in the legend.
        assert page.eval_on_selector_all(f"{chart} .u-legend .u-series",
                                         "s => s.length") == 10, chart  # x and 9 series
    page.locator("#section-noise").screenshot(path=str(ARTIFACTS / "run-page-noise.png"))
    assert page.console_errors == []
    context.close()


def test_certificate_prints_on_at_most_two_a4_pages(browser, live):
    run_id = run_id_of(live, SERIAL)
    context, page = login(browser, live, "erik")
    page.goto(live.url + f"/runs/{run_id}")
    with page.expect_download() as rec:
        page.click("#download-recording")
    recording = Path(rec.value.path()).read_bytes()
    page.click("#certificate-link")
    page.wait_for_selector("#certificate")
    assert page.inner_text("#cert-serial") == SERIAL
    assert page.inner_text("#cert-result") == "PASS"
    assert page.inner_text("#cert-fixture").startswith("device ")
    assert hashlib.sha256(recording).hexdigest() in page.inner_text("#cert-recording")
    assert len(page.query_selector_all("#cert-coefficients tbody tr")) == 24
    shot(page, "certificate")
    # What the browser prints: the print style sheet on A4, counted in Chromium's PDF.
    page.emulate_media(media="print")
    shot(page, "certificate-print-media")
    assert not page.is_visible("header.top") and not page.is_visible("#print")
    chromium_pdf = page.pdf(format="A4", print_background=True)
    (ARTIFACTS / "certificate-chromium.pdf").write_bytes(chromium_pdf)
    assert 1 <= pages(chromium_pdf) <= 2
    page.emulate_media(media="screen")
    # The station's own PDF of the same page (WeasyPrint).
    with page.expect_download() as dl:
        page.click("#download-pdf")
    station_pdf = Path(dl.value.path()).read_bytes()
    (ARTIFACTS / "certificate-station.pdf").write_bytes(station_pdf)
    assert 1 <= pages(station_pdf) <= 2
    assert SERIAL in pypdf.PdfReader(io.BytesIO(station_pdf)).pages[0].extract_text()
    assert page.console_errors == []
    context.close()


def test_unit_page_by_serial_and_old_numeric_links(browser, live):
    context, page = login(browser, live, "erik")
    page.goto(live.url + f"/units/{SERIAL}")
    assert page.inner_text("h1") == f"Unit {SERIAL}"
    unit_id = live.db.query_one("SELECT id FROM units WHERE serial = ?", (SERIAL,))["id"]
    page.goto(live.url + f"/units/{unit_id}")
    assert page.url == live.url + f"/units/{SERIAL}"
    shot(page, "unit-by-serial")
    response = page.goto(live.url + "/units/IMU-2026-0042")
    assert response.status == 404 and "no unit has the serial number" in page.inner_text("main")
    context.close()


def test_trends_points_for_few_units_and_a_histogram_for_many(browser, live):
    context, page = login(browser, live, "erik")
    page.goto(live.url + f"/trends?param=kxx&serial={SERIAL}")
    page.wait_for_selector("#unit-chart[data-drawn] canvas")
    page.wait_for_selector("#across-chart[data-drawn] canvas")
    # One run, one unit: a point with its sigma bar in each chart, not a bar across the axis.
    assert page.get_attribute("#unit-chart", "data-error-bars") == "1"
    assert page.get_attribute("#across-chart", "data-kind") == "points"
    assert page.get_attribute("#across-chart", "data-error-bars") == "1"
    shot(page, "trends-one-unit")
    profile = short_profile()  # the live station's: its |value| limits are production's
    for i in range(40):
        value = (-1) ** i * i * 100e-6  # up to 3900 ppm: the limits are drawn
        store_judged_run(live.db, f"SN-T{i:03d}", value, 2e-5, profile=profile,
                         started_at=f"2026-11-{1 + i % 28:02d}T09:00:00.000Z")
    page.reload()
    page.wait_for_selector("#across-chart[data-drawn] canvas")
    assert page.get_attribute("#across-chart", "data-kind") == "histogram"
    assert page.get_attribute("#across-chart", "data-lines") == "2"  # ±limit
    inked = page.evaluate("""() => { const c = document.querySelector('#across-chart canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }""")
    assert inked > 2000, inked
    shot(page, "trends-many-units")
    assert page.console_errors == []
    context.close()

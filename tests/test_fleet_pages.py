"""The fleet's engineer pages, as users reach them: `srt-station fleet user create`, then
`srt-station fleet serve` on a real PostgreSQL cluster, the station's login (CSRF, rate
limits, argon2) and the station's unit page with one unit's runs from two stations; in
Debian's headless Chromium too."""

from __future__ import annotations

import re
import subprocess
from datetime import timedelta
from pathlib import Path

import httpx
import pytest

from tests.browser import CHROMIUM, chromium_browser, login, shot  # noqa: F401
from tests.fleet_support import CLI, T0, FleetProcess, record, record_bytes
from tests.pgcluster import free_port
from tests.users import PASSWORDS

pytestmark = pytest.mark.timeout(180)

SERIAL = "SN-77"


def _store(url: str, station: str, run_id: int, serial: str, hours: int, outcome: str,
           reasons: list[str], kxx: float = 1e-6) -> None:
    import psycopg

    from fleet import ingest

    rec = {**record(run_id, serial, station, T0 + timedelta(hours=hours), outcome=outcome,
                    values={"kxx": kxx}), "reasons": reasons}
    with psycopg.connect(url, autocommit=True) as conn:
        ingest.store_run(conn, station, ingest.parse_push(record_bytes(rec)))


def _user(url: str, name: str, role: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "fleet", "user", "create", name, "--role", role,
                           "--database", url], input=PASSWORDS.get(name, "short") + "\n",
                          capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def fleet(pg_cluster, fleet_template):
    url = pg_cluster.create_database("fleet_pages", template=fleet_template)
    try:
        for name, role in (("erik", "engineer"), ("olga", "operator")):
            p = _user(url, name, role)
            assert p.returncode == 0, p.stderr
        _store(url, "line-1", 11, SERIAL, 1, "FAIL", ["kxx beyond its limit"], kxx=7e-6)
        _store(url, "line-2", 4, SERIAL, 5, "PASS", [], kxx=2e-6)
        _store(url, "line-2", 5, "SN-OTHER", 30, "PASS", [], kxx=4e-6)
        with FleetProcess(url, free_port()) as server:
            server.database_url = url
            yield server
    finally:
        pg_cluster.drop_database("fleet_pages")


def _login(client: httpx.Client, name: str, password: str) -> httpx.Response:
    client.get("/login")
    return client.post("/login", data={"username": name, "password": password,
                                       "csrf_token": client.cookies.get("srt_login_csrf"),
                                       "next": "/"})


def test_user_create_refuses_what_the_station_refuses(fleet):
    p = _user(fleet.database_url, "erik", "engineer")
    assert p.returncode != 0 and "already exists" in p.stderr
    p = _user(fleet.database_url, "shorty", "engineer")
    assert p.returncode != 0 and "too short" in p.stderr
    listing = subprocess.run([*CLI, "fleet", "user", "list", "--database",
                              fleet.database_url], capture_output=True, text=True, timeout=60)
    assert listing.returncode == 0 and "erik\tengineer" in listing.stdout
    assert PASSWORDS["erik"] not in listing.stdout


def test_login_and_the_merged_unit_page(fleet):
    with httpx.Client(base_url=fleet.url, timeout=30) as c:
        # Anonymous: to the login form; a wrong password is refused as on a station.
        r = c.get(f"/units/{SERIAL}")
        assert r.status_code == 303 and r.headers["location"].startswith("/login")
        assert _login(c, "erik", "wrong-password").status_code == 401
        assert "srt_session" not in c.cookies
        r = _login(c, "erik", PASSWORDS["erik"])
        assert r.status_code == 303 and r.headers["location"] == "/"
        home = c.get("/")
        assert home.status_code == 200 and "line-1" in home.text and "line-2" in home.text
        assert home.headers["cache-control"] == "no-store"
        assert "script-src 'self'" in home.headers["content-security-policy"]
        r = c.get("/find", params={"serial": SERIAL})
        assert r.status_code == 303 and r.headers["location"] == f"/units/{SERIAL}"
        page = c.get(f"/units/{SERIAL}")
        assert page.status_code == 200
        rows = re.findall(r"<tr><td>(line-\d)</td><td>(\d+)</td>", page.text)
        assert rows == [("line-2", "4"), ("line-1", "11")]  # newest first, both stations
        assert "kxx beyond its limit" in page.text and "SN-OTHER" not in page.text
        assert 'href="/runs/' not in page.text  # the run pages are the stations'
        missing = c.get("/units/NO-SUCH")
        assert missing.status_code == 404 and "NO-SUCH" in missing.text
        # State changes need the session's CSRF token: logout without it is refused.
        assert c.post("/logout").status_code == 403
        token = re.search(r'name="csrf_token" value="([^"]+)"', home.text).group(1)
        assert c.post("/logout", data={"csrf_token": token}).status_code == 303
        assert c.get(f"/units/{SERIAL}").status_code == 303


def test_trends_by_station_and_by_model(fleet):
    with httpx.Client(base_url=fleet.url, timeout=30) as c:
        assert _login(c, "erik", PASSWORDS["erik"]).status_code == 303
        page = c.get("/trends", params={"param": "kxx", "by": "station", "bucket": "day"})
        assert page.status_code == 200
        rows = re.findall(r"<tr><td>(line-\d)</td><td class=\"num\">(\d+)</td>"
                          r"<td class=\"num\">([^<]+)</td>", page.text)
        # kxx in ppm: line-2's two runs (2 and 4 ppm) pooled, line-1's one run (7 ppm).
        assert [(g, int(n), float(m)) for g, n, m in rows] == [("line-2", 2, 3.0),
                                                                ("line-1", 1, 7.0)]
        assert 'id="chart-groups"' in page.text and "3 runs in 2 groups" in page.text
        model = c.get("/trends", params={"param": "kxx", "by": "model", "station": "line-1"})
        assert re.findall(r"<tr><td>(IMU-A)</td><td class=\"num\">(\d+)</td>", model.text
                          ) == [("IMU-A", "1")]
        assert c.get("/trends", params={"by": "colour"}).status_code == 400
        assert c.get("/trends", params={"date_from": "yesterday"}).status_code == 400
        empty = c.get("/trends", params={"date_from": "2030-01-01"})
        assert empty.status_code == 200 and "No run of the fleet" in empty.text


def test_pages_need_an_engineer_and_not_a_token(fleet):
    with httpx.Client(base_url=fleet.url, timeout=30) as c:
        assert _login(c, "olga", PASSWORDS["olga"]).status_code == 303
        assert c.get(f"/units/{SERIAL}").status_code == 403
    r = httpx.get(fleet.url + f"/units/{SERIAL}", timeout=30,
                  headers={"Authorization": "Bearer srt_" + "x" * 43})
    assert r.status_code == 303


def test_behind_tls_the_session_cookie_is_secure(fleet):
    with FleetProcess(fleet.database_url, free_port(), "--behind-tls") as tls, \
            httpx.Client(base_url=tls.url, timeout=30) as c:
        # The login form's cookie is Secure too: a browser sends it back over TLS only,
        # so over this plain loopback connection the test hands it back itself.
        form = c.get("/login")
        csrf = form.cookies.get("srt_login_csrf")
        assert "Secure" in form.headers["set-cookie"]
        r = c.post("/login", headers={"Cookie": f"srt_login_csrf={csrf}"},
                   data={"username": "erik", "password": PASSWORDS["erik"],
                         "csrf_token": csrf, "next": "/"})
        assert r.status_code == 303
        cookie = next(v for k, v in r.headers.multi_items()
                      if k == "set-cookie" and v.startswith("srt_session="))
        assert "Secure" in cookie and "HttpOnly" in cookie
        assert r.headers["strict-transport-security"].startswith("max-age=")
    p = subprocess.run([*CLI, "fleet", "serve", "--database", fleet.database_url,
                        "--trusted-proxy", "not-an-address"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "--trusted-proxy" in p.stderr


def test_unit_page_in_a_browser(browser, fleet):
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (make chromium)")
    context, page = login(browser, fleet, "erik")
    try:
        page.fill("#find-serial", SERIAL)
        page.keyboard.press("Enter")
        page.wait_for_url(fleet.url + f"/units/{SERIAL}")
        cells = page.locator("tbody tr td:first-child").all_inner_texts()
        assert cells == ["line-2", "line-1"]
        assert page.locator("h1").inner_text() == f"Unit {SERIAL}"
        assert "calibrated at line-1, line-2" in page.inner_text("main")
        shot(page, "fleet-unit-two-stations")
        page.click("nav a[href='/trends']")
        page.select_option("#trend-by", "station")
        page.click("main form button[type=submit]")
        page.wait_for_selector("#groups-chart[data-drawn]")
        assert page.locator("#trend-groups tbody tr").count() == 2
        shot(page, "fleet-trends-by-station")
        assert page.console_errors == []
    finally:
        context.close()

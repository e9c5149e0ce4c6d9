"""Issue 22, the station's half: one serial rule at every entry, downloads named safely
for any stored value.

Against real servers on loopback (tests/test_security.py's `live_station`, the simulated
station of tests/web_live.py, `srt-station fleet serve` on the suite's PostgreSQL) with
real HTTP, raw sockets where the client must misbehave, and real SQLite files.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote, unquote

import httpx
import pytest

from app.middleware.downloads import attachment
from station import cli
from station.serials import SERIAL_RULE, serial_problem
from station.sim.physics.scenario import ScenarioConfig
from station.store import Database, open_database
from station.store import users as store_users
from station.store.tokens import create_token
from tests.stored_runs import store_simulated_run
from tests.test_security import Live, csrf_of, live_station, logged_in
from tests.test_verdict_views import profile_123
from tests.web_live import LiveStation, start_live_station

#: What `calibrate --serial` used to accept: non-ASCII, a header parameter, a header line.
ODD = ("ÜNIT-ñ-测试", 'x"; filename="evil.exe', "SN-1\r\nX-Evil: 1")
#: More that the rule refuses: lower case, too short, too long, a leading dash.
ALSO_ODD = ("sn-0001", "AB", "A" * 33, "-SN-1", "SN 1")


def test_the_rule_keeps_what_labels_carry_and_names_itself():
    for good in ("SN-0001", "ABC", "A" * 32, "0-1-2"):
        assert serial_problem(good) is None, good
    for bad in ODD + ALSO_ODD:
        problem = serial_problem(bad)
        assert problem is not None and SERIAL_RULE in problem, bad
        assert "\r" not in problem and "\n" not in problem  # quoted safely in messages
    assert "empty" in (serial_problem("") or "")


# -- the serial rule at every entry --------------------------------------------------


@pytest.fixture
def station(users_db) -> Iterator[Live]:
    with live_station(users_db, Path(users_db.path)) as live:
        yield live


@pytest.fixture(scope="module")
def sim_station(tmp_path_factory, users_template) -> Iterator[LiveStation]:
    path = tmp_path_factory.mktemp("streams") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    with db.write() as conn:
        for name in ("sse-logout", "sse-disabled", "sse-password", "sse-expired"):
            store_users.create_user(conn, name, "operator", "stream-pw-1")
    station = start_live_station(db, path)
    yield station
    station.close()
    db.close()
    assert not station.errors, station.errors


def _units(db: Database) -> list[str]:
    with db.read() as conn:
        return [r[0] for r in conn.execute("SELECT serial FROM units")]


def test_odd_serials_are_refused_by_the_panel(sim_station):
    with logged_in(sim_station, "olga") as c:  # type: ignore[arg-type]
        csrf = csrf_of(c, "/")
        for serial in ODD + ALSO_ODD:
            for route in ("/run/confirm", "/run/start"):
                r = c.post(route, data={"serial": serial, "csrf_token": csrf})
                assert r.status_code == 422, (route, serial, r.status_code)
                assert "is not a valid serial number" in r.text
                assert "3 to 32 capital letters" in r.text
        r = c.post("/run/confirm", data={"serial": "SN-0001", "csrf_token": csrf})
        assert r.status_code == 200 and "SN-0001" in r.text
    assert _units(sim_station.db) == []


def test_odd_serials_are_refused_by_the_api(station):
    _, secret = create_token(station.db, "mes")
    with httpx.Client(base_url=station.url, timeout=30,
                      headers={"Authorization": f"Bearer {secret}"}) as c:
        for serial in ODD + ALSO_ODD:
            for r in (c.get("/api/v1/runs", params={"serial": serial}),
                      c.get(f"/api/v1/units/{quote(serial, safe='')}"),
                      c.get(f"/api/v1/units/{quote(serial, safe='')}/repeatability",
                            params={"runs": "1,2"})):
                assert r.status_code == 422, (r.url, r.status_code, r.text)
                assert r.headers["content-type"].startswith("application/problem+json")
                assert SERIAL_RULE in r.json()["detail"], r.json()
        assert c.get("/api/v1/runs", params={"serial": "SN-0001"}).status_code == 200
        assert c.get("/api/v1/units/SN-0001").status_code == 404  # well-formed, unknown


def test_odd_serials_are_refused_by_the_cli(tmp_path, capsys):
    db_path = tmp_path / "station.db"
    for serial in ODD + ALSO_ODD:
        code = cli.main(["calibrate", "--sim", f"--serial={serial}", "--db", str(db_path)])
        err = capsys.readouterr().err
        assert code == 2, err
        assert "srt-station calibrate: --serial:" in err and SERIAL_RULE in err, err
    # One per slot: the slot is named.
    code = cli.main(["calibrate", "--sim", "--slots", "2", "--serial", "SN-0001,sn-2",
                     "--db", str(db_path)])
    err = capsys.readouterr().err
    assert code == 2 and "--serial (slot 2):" in err and "“sn-2”" in err, err
    code = cli.main(["simulate", "--serial", ODD[1], "--out", str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "srt-station simulate: --serial:" in err, err
    assert not (tmp_path / "x.npz").exists()
    db = open_database(db_path)
    try:
        assert _units(db) == []
    finally:
        db.close()


# -- downloads of values stored before the rule --------------------------------------


#: The one form of the header: an ASCII quoted `filename` that nothing can end early, and
#: optionally `filename*` (RFC 5987: UTF-8, percent-encoded).
_DISPOSITION = re.compile(
    r'attachment; filename="(?P<plain>[A-Za-z0-9._+-]+)"'
    r"(?:; filename\*=UTF-8''(?P<star>[A-Za-z0-9%._~-]+))?")


def _filename(header: str) -> tuple[str, str | None]:
    """(filename, decoded filename* or None) of a Content-Disposition value; fails on
    anything but one attachment with one name and at most one encoded name."""
    m = _DISPOSITION.fullmatch(header)
    assert m, header
    star = m["star"]
    return m["plain"], None if star is None else unquote(star, encoding="utf-8",
                                                         errors="strict")


def test_content_disposition_of_any_name():
    assert attachment("SN-0001-run7.npz") == {
        "Content-Disposition": 'attachment; filename="SN-0001-run7.npz"'}
    for name in ("ÜNIT-ñ-测试-run7.npz", 'x"; filename="evil.exe-run7.npz', "a\r\nb;c\\d/e",
                 "\x00"):
        plain, star = _filename(attachment(name)["Content-Disposition"])
        assert star == name and plain.isascii()


@pytest.fixture(scope="module")
def odd_station(tmp_path_factory, users_template) -> Iterator[tuple[Live, int]]:
    """A station with one solved run with raw data (three sequences, 100 Hz): its unit's
    serial is then set to each odd value in the database, as one written before the rule."""
    tmp = tmp_path_factory.mktemp("odd")
    path = tmp / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    cfg = ScenarioConfig(sequences=("1", "2", "3"), sample_rate_hz=100.0, window_s=4.0,
                         noise=False, serial="SN-ODD")
    from station.config import load_profile

    run_id = store_simulated_run(db, cfg, profile=load_profile(profile_123(tmp)))
    try:
        with live_station(db, path) as live:
            yield live, run_id
    finally:
        db.close()


def _set_serial(db: Database, serial: str) -> None:
    with db.write() as conn:  # what a database from before the rule may hold
        conn.execute("UPDATE units SET serial = ?", (serial,))


def test_downloads_of_stored_odd_serials_are_well_formed(odd_station):
    live, run_id = odd_station
    _, secret = create_token(live.db, "mes")
    with logged_in(live, "erik") as c:
        for serial in ODD:
            _set_serial(live.db, serial)
            for path, suffix in ((f"/runs/{run_id}/recording.npz", f"-run{run_id}.npz"),
                                 (f"/runs/{run_id}/coefficients.json",
                                  f"-run{run_id}-coefficients.json")):
                r = c.get(path)
                assert r.status_code == 200, (serial, path, r.status_code, r.text[:300])
                plain, star = _filename(r.headers["content-disposition"])
                assert star == serial + suffix, (plain, star)
                assert "evil.exe" not in plain or plain.startswith("x__")
            body = json.loads(c.get(f"/runs/{run_id}/coefficients.json").content)
            assert body["serial"] == serial
            # The unit page opens, from the link the run's page gives.
            r = c.get(f"/units/{quote(serial, safe='')}")
            assert r.status_code == 200, (serial, r.status_code)
            assert f'/runs/{run_id}"' in r.text
    # The certificate (here from the API, which the fleet serves too): the non-ASCII
    # serial, once a 500 (latin-1 encoding of the header).
    _set_serial(live.db, ODD[0])
    r = httpx.get(f"{live.url}/api/v1/runs/{run_id}/certificate", timeout=60,
                  headers={"Authorization": f"Bearer {secret}"})
    if r.status_code == 503:
        pytest.skip(f"no PDF on this machine: {r.text[:200]}")
    assert r.status_code == 200, (r.status_code, r.text[:300])
    _, star = _filename(r.headers["content-disposition"])
    assert star == f"{ODD[0]}-run{run_id}-certificate.pdf"

"""One verdict per parameter, everywhere (issue 9, part 1 acceptance).

Tried as a new user would: a product profile of only Table 1 sequences 1, 2 and 3 (a copy
of the default with `order` changed), `srt-station calibrate --sim --profile FILE --json`
in its own process. Those sequences cannot observe every parameter, so the run FAILs, and
the run page, `GET /api/v1/runs/{id}`, the coefficients JSON (page download and API),
the coefficients CSV and `calibrate --json` show the same verdict for every parameter.
"""

from __future__ import annotations

import csv
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import AppSettings
from station.config import DEFAULT_PROFILE
from station.srt.params import PARAM_NAMES
from station.store import open_database
from station.store.tokens import create_token
from tests.users import PASSWORDS, login

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

#: The run page's labels (app/presenters/coefficients.py) back to the stored verdicts.
PAGE = {"PASS": "pass", "FAIL": "fail", "NOT OBSERVABLE": "not_observable",
        "no limit": "no_limit", "not judged": "not_judged"}


def profile_123(tmp_path: Path) -> Path:
    text = Path(DEFAULT_PROFILE).read_text()
    text = re.sub(r"order = \[[^\]]*\]", 'order = ["1", "2", "3"]', text, flags=re.S)
    text = text.replace('name = "default"', 'name = "three-sequences"')
    text = text.replace("length_s = 10.0", "length_s = 2.0")
    path = tmp_path / "three.toml"
    path.write_text(text)
    return path


def page_verdicts(html: str) -> dict[str, str]:
    table = html[html.index('id="coefficients"'):]
    table = table[:table.index("</table>")]
    out = {}
    for row in re.findall(r"<tr[^>]*>(.*?)</tr>", table, re.S)[1:]:
        cells = re.findall(r"<td[^>]*>([^<]*)</td>", row)
        out[cells[0]] = PAGE[cells[7]]
    return out


@pytest.mark.calibration
def test_three_sequence_profile_fails_and_every_view_agrees(tmp_path: Path, users_template):
    db_path = tmp_path / "station.db"
    db_path.write_bytes(users_template.read_bytes())  # the users, without hashing again
    p = subprocess.run(
        [sys.executable, "-m", "station.cli", "calibrate", "--sim", "--serial", "SN-123",
         "--profile", str(profile_123(tmp_path)), "--speed", "50", "--rate", "200",
         "--db", str(db_path), "--json"],
        capture_output=True, text=True, timeout=200)
    assert p.stdout.strip(), p.stderr
    cli = json.loads(p.stdout)
    assert p.returncode == 1 and cli["outcome"] == "FAIL", cli["reasons"]
    assert any(r.startswith("not observable with this profile's sequences") for r in
               cli["reasons"])
    run_id = cli["run_id"]
    views: dict[str, dict[str, str]] = {
        "calibrate --json": {r["name"]: r["verdict"] for r in cli["verdicts"]["parameters"]}}

    db = open_database(db_path)
    try:
        _, secret = create_token(db, "verdict-test")
        with TestClient(create_app(AppSettings(db_path=db_path), db=db)) as c:
            assert login(c, "erik", PASSWORDS["erik"]).status_code == 303
            page = c.get(f"/runs/{run_id}")
            assert page.status_code == 200
            views["run page"] = page_verdicts(page.text)
            body = c.get(f"/runs/{run_id}/coefficients.json").json()
            views["coefficients.json"] = {r["name"]: r["verdict"]
                                          for r in body["verdicts"]["parameters"]}
            api = {"Authorization": f"Bearer {secret}"}
            record = c.get(f"/api/v1/runs/{run_id}", headers=api).json()
            assert record["outcome"] == "FAIL" and record["reasons"] == cli["reasons"]
            views["GET /api/v1/runs/{id}"] = {
                r["name"]: r["verdict"] for r in record["coefficient_set"]["parameters"]}
            coef = c.get(f"/api/v1/runs/{run_id}/coefficients", headers=api).json()
            views["API coefficients JSON"] = {
                r["name"]: r["verdict"] for r in coef["coefficient_set"]["parameters"]}
            text = c.get(f"/api/v1/runs/{run_id}/coefficients",
                         headers={**api, "Accept": "text/csv"}).text
            csv_rows = list(csv.DictReader(io.StringIO(text)))
            # Each loadable entry carries the verdict of the parameter estimated for it.
            views["coefficients CSV"] = {r["parameter"]: r["verdict"] for r in csv_rows
                                         if r["parameter"]}
            outbox = json.loads(db.query_one("SELECT payload FROM outbox WHERE run_id = ?",
                                             (run_id,))["payload"])
            views["outbox payload"] = {r["name"]: r["verdict"]
                                       for r in outbox["coefficient_set"]["parameters"]}
    finally:
        db.close()

    reference = views["calibrate --json"]
    assert set(reference) == set(PARAM_NAMES)
    assert "not_observable" in reference.values()  # 1, 2, 3 cannot see everything
    for name, view in views.items():
        assert view == reference, name


def test_a_set_stored_before_verdicts_is_shown_not_judged(users_db, tmp_path: Path):
    """A coefficient set from before migration 0002 (no verdicts column value) is shown
    with its values and "not judged" everywhere, never judged a second time."""
    from tests.stored_runs import store_light_run

    run_id = store_light_run(users_db, "SN-OLD", coefficients=False)
    unit_id = users_db.query_one("SELECT unit_id FROM runs WHERE id = ?", (run_id,))[0]
    errors = dict.fromkeys(PARAM_NAMES, 1e-5) | {"kxx": 0.5}  # far beyond any limit
    with users_db.write() as conn:
        conn.execute(
            'INSERT INTO coefficient_sets (unit_id, run_id, kind, "values", errors, sigma, '
            "passed) VALUES (?, ?, 'solved', ?, ?, ?, 1)",
            (unit_id, run_id, json.dumps({}), json.dumps(errors),
             json.dumps(dict.fromkeys(PARAM_NAMES, 1e-7))))
    _, secret = create_token(users_db, "old")
    with TestClient(create_app(AppSettings(db_path=tmp_path / "station.db"),
                               db=users_db)) as c:
        assert login(c, "erik", PASSWORDS["erik"]).status_code == 303
        page = c.get(f"/runs/{run_id}").text
        assert set(page_verdicts(page).values()) == {"not_judged"}
        assert "recorded before verdicts were stored" in page
        record = c.get(f"/api/v1/runs/{run_id}",
                       headers={"Authorization": f"Bearer {secret}"}).json()
    params = record["coefficient_set"]["parameters"]
    assert {p["verdict"] for p in params} == {"not_judged"}
    assert params[0]["value"] == 0.5 and record["coefficient_set"]["checks"] == []


def test_the_mes_record_gives_the_limits_of_its_verdict_table(tmp_path: Path):
    """The record's `limits` are those its run was judged against: the stored verdict
    table's rows; the stored profile gives only what no row holds (a parameter not
    estimated, a run not judged)."""
    from station.mes.records import run_record
    from station.store.runs import add_coefficient_set, unit_id
    from station.verdict import VerdictTable
    from tests.stored_runs import store_light_run

    db = open_database(tmp_path / "station.db")
    judged = store_light_run(db, "SN-1")
    aborted = store_light_run(db, "SN-2", "ABORTED")
    with db.read() as conn:
        profile_kxx = run_record(conn, aborted)["limits"]["kxx"]
        stored = json.loads(conn.execute(
            "SELECT verdicts FROM coefficient_sets WHERE run_id = ?", (judged,)).fetchone()[0])
    # A table whose kxx row differs from the profile: the record follows the table.
    rows = [{**p, "max_abs": 1.25e-3} if p["name"] == "kxx" else p
            for p in stored["parameters"]]
    table = VerdictTable.from_dict({**stored, "parameters": rows})
    with db.write() as conn:
        add_coefficient_set(conn, unit_id=unit_id(conn, "SN-1"), run_id=judged, kind="solved",
                            values={}, errors=None, sigma=None, verdicts=table)
    with db.read() as conn:
        record = run_record(conn, judged)
        not_judged = run_record(conn, aborted)
    assert profile_kxx["max_abs"] != 1.25e-3
    assert record["limits"]["kxx"] == {"max_abs": 1.25e-3,
                                       "max_sigma": profile_kxx["max_sigma"]}
    assert record["limits"]["gxx"] == {"max_abs": None, "max_sigma": None}  # not estimated
    assert list(record["limits"]) == list(not_judged["limits"])  # every parameter, in order
    db.close()

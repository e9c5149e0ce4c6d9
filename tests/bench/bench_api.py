"""GET /api/v1/runs with 100,000 runs in the database: page latency over real HTTP.

Target: p95 < 50 ms per page. Baseline: the bare SQL query of the same page on a reader
connection (no HTTP, no auth, no JSON), measured in the same run.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx

from app.api.cursor import Cursor
from station.mes.records import RunFilter, list_runs
from station.store import open_database
from station.store.timestamps import parse_utc
from station.store.tokens import create_token
from tests.test_api_support import api_server

N_RUNS = 100_000
N_UNITS = 20_000
PAGE = 50


def _fill(db) -> None:
    t0 = datetime(2025, 1, 1, tzinfo=UTC)
    with db.write() as conn:
        conn.execute("INSERT INTO stations (name) VALUES ('bench')")
        conn.executemany(
            "INSERT INTO units (serial, model) VALUES (?, 'BENCH')",
            [(f"SN-{i:06d}",) for i in range(N_UNITS)],
        )
        rows = []
        for i in range(N_RUNS):
            ts = (t0 + timedelta(seconds=300 * i)).isoformat(timespec="milliseconds")
            outcome = "FAIL" if i % 7 == 0 else "PASS"
            rows.append((i % N_UNITS + 1, ts.replace("+00:00", "Z"), outcome,
                         json.dumps([f"bench run {i}"])))
        conn.executemany(
            "INSERT INTO runs (unit_id, station_id, operator, profile_name, profile_version, "
            "status, outcome, reasons, started_at, ended_at, software_version, config_hash) "
            "VALUES (?, 1, 'bench', 'default', 1, 'finished', ?, ?, ?, ?, '0.1.0', 'cfg')",
            [(u, o, r, ts, ts) for u, ts, o, r in rows],
        )


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(p / 100 * (len(xs) - 1)))]


def main() -> None:
    with tempfile.TemporaryDirectory() as d:
        db = open_database(Path(d) / "bench.db")
        t = time.perf_counter()
        _fill(db)
        print(f"filled {N_RUNS} runs of {N_UNITS} units in {time.perf_counter() - t:.1f} s")
        _, secret = create_token(db, "bench")
        with api_server(db) as server, httpx.Client(
            base_url=server.url + "/api/v1", headers={"Authorization": f"Bearer {secret}"}
        ) as client:
            client.get("/runs")  # warm up
            scenarios = {
                "newest first, walk 200 pages": ({}, 200),
                "since (ascending), walk 200 pages": ({"since": "2025-06-01T00:00:00.000Z"}, 200),
                "outcome=FAIL, walk 100 pages": ({"outcome": "FAIL"}, 100),
                "serial=SN-000123, 1 page": ({"serial": "SN-000123"}, 1),
            }
            all_http: list[float] = []
            all_sql: list[float] = []
            for name, (params, pages) in scenarios.items():
                http_ms: list[float] = []
                sql_ms: list[float] = []
                cursor = None
                for _ in range(pages):
                    q = {**params, "limit": PAGE, **({"cursor": cursor} if cursor else {})}
                    t = time.perf_counter()
                    r = client.get("/runs", params=q)
                    http_ms.append((time.perf_counter() - t) * 1000)
                    r.raise_for_status()
                    body = r.json()
                    # The same page as a bare SQL query (keyset from the previous page).
                    since = params.get("since")
                    flt = RunFilter(since=None if since is None else parse_utc(since),
                                    outcome=params.get("outcome"),
                                    serial=params.get("serial"))
                    direction = "asc" if "since" in params else "desc"
                    after = None
                    if cursor:
                        c = Cursor.decode(cursor)
                        after = (c.started_at, c.run_id)
                    t = time.perf_counter()
                    with db.read() as conn:
                        rows = list_runs(conn, flt, direction=direction, after=after,
                                         limit=PAGE + 1)
                    sql_ms.append((time.perf_counter() - t) * 1000)
                    assert [int(x["id"]) for x in rows[:PAGE]] == [x["id"] for x in body["runs"]]
                    cursor = body["next_cursor"]
                    if cursor is None:
                        break
                all_http += http_ms
                all_sql += sql_ms
                print(
                    f"{name:<36} pages {len(http_ms):>4}  "
                    f"HTTP p50 {statistics.median(http_ms):6.2f} p95 {_pct(http_ms, 95):6.2f} ms  "
                    f"SQL p50 {statistics.median(sql_ms):6.3f} p95 {_pct(sql_ms, 95):6.3f} ms"
                )
        db.close()
    p95 = _pct(all_http, 95)
    base = _pct(all_sql, 95)
    print(f"all pages: HTTP p95 {p95:.2f} ms (target < 50 ms: {'met' if p95 < 50 else 'MISSED'}); "
          f"bare SQL p95 {base:.3f} ms; ratio HTTP/SQL {p95 / base:.1f}x")

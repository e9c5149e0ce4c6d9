"""The fleet server with 200 stations and 1,000,000 runs in PostgreSQL (tests/bench/fleet_data.py;
$SRT_FLEET_BENCH_RUNS=100000 builds a smaller set for a quick look, its size printed).

Figures, each beside a baseline measured in the same run:

- ingest: full run records pushed through the real endpoint (`fleet serve` in its own
  process, multipart as `srt-station push` sends, 8 stations at once); target >= 200
  records/s. Baseline: the same records stored by fleet.ingest in this process, one by one.
- GET /api/v1/runs pages (first, deep keyset pages, by station, outcome, serial, since);
  target p95 < 50 ms. Baseline: the bare storage query of the same page.
- a unit's merged history (GET /api/v1/units/{serial} and the storage query); < 20 ms.
- the engineer's unit page (GET /units/{serial}, logged in) against its storage query;
  < 20 ms; the fleet's trends page against its storage trend; < 300 ms.
- a trend of one parameter across the whole fleet (all 1,000,000 runs) by station and
  week, by model and month; < 300 ms. Baseline: counting that parameter's index entries.
- re-processing throughput: 1 and 2 `fleet worker` processes against one process
  processing the same recordings from files (no database, no queue).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import random
import statistics
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import psycopg

from app.api.cursor import Cursor
from fleet import ingest, storage
from fleet.db import iso, open_fleet
from tests.bench import fleet_data
from tests.fleet_support import FleetProcess, create_token
from tests.pgcluster import free_port

PAGE = 50
INGEST_STATIONS = 8
INGEST_PER_STATION = 250
BASELINE_RECORDS = 400


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, round(p / 100 * (len(xs) - 1)))]


def _ms(t: float) -> float:
    return (time.perf_counter() - t) * 1000.0


def _row(name: str, http: list[float], base: list[float] | None = None) -> str:
    text = f"  {name:<40} n {len(http):>4}  p50 {statistics.median(http):7.2f}  " \
           f"p95 {_pct(http, 95):7.2f} ms"
    if base:
        text += f"   baseline p50 {statistics.median(base):6.2f} p95 {_pct(base, 95):6.2f} ms"
    return text


# -- a real record -------------------------------------------------------------------------


def sample_run() -> dict[str, Any]:
    """A real station record, profile and recording (one simulated calibration, cached)."""
    cache = fleet_data.bench_dir() / "sample"
    if (cache / "record.json").is_file():
        return {"record": json.loads((cache / "record.json").read_text()),
                "profile": json.loads((cache / "profile.json").read_text()),
                "recording": (cache / "recording.npz").read_bytes()}
    import tempfile

    from station.mes.fleet import _recording_bytes
    from station.mes.records import run_record
    from station.store import open_database
    from tests.fleet_support import calibrate_sim

    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        db = open_database(Path(d) / "station.db")
        try:
            run_id = asyncio.run(calibrate_sim(db, "bench-station", "SN-BENCH"))
            with db.read() as conn:
                record = run_record(conn, run_id)
            profile = json.loads(db.query_one("SELECT profile FROM runs WHERE id = ?",
                                              (run_id,))[0])
            recording = _recording_bytes(db, run_id)
        finally:
            db.close()
    (cache / "record.json").write_text(json.dumps(record))
    (cache / "profile.json").write_text(json.dumps(profile))
    (cache / "recording.npz").write_bytes(recording)
    return {"record": record, "profile": profile, "recording": recording}


def _variant(base: dict[str, Any], station: str, run_id: int, serial: str,
             started: datetime, model: str | None = None) -> dict[str, Any]:
    """`base` as run `run_id` of `station` on unit `serial`, of its `model` (a push naming
    another model than the unit's is refused)."""
    rec = dict(base)
    model = model or base.get("model")
    rec.update(id=run_id, station=station, serial=serial, started_at=iso(started),
               ended_at=iso(started + timedelta(minutes=9)), model=model,
               unit={**(base.get("unit") or {}), "serial": serial, "model": model})
    return rec


# -- reads ---------------------------------------------------------------------------------


def bench_reads(url: str, fleet: FleetProcess, reader: str) -> None:
    rng = random.Random(5)
    db = open_fleet(url, max_size=2)
    with db.connection() as conn:
        max_id = conn.execute("SELECT max(id) FROM runs").fetchone()[0]
        conn.commit()

    def random_run() -> tuple[datetime, int, str, str]:
        with db.connection() as conn:
            row = conn.execute("SELECT r.started_at, r.id, u.serial, s.name FROM runs r "
                               "JOIN units u ON u.id = r.unit_id JOIN stations s ON "
                               "s.id = r.station_id WHERE r.id >= %s ORDER BY r.id LIMIT 1",
                               (rng.randint(1, max_id),)).fetchone()
            conn.commit()
        return row

    print("GET /api/v1/runs (limit 50), HTTP to `fleet serve`; baseline the bare query:")
    all_http: list[float] = []
    all_sql: list[float] = []
    with httpx.Client(base_url=fleet.url + "/api/v1",
                      headers={"Authorization": f"Bearer {reader}"}, timeout=60) as client:
        client.get("/runs")
        scenarios = [("newest first, first page", 50, lambda: ({}, None)),
                     ("deep keyset pages (random cursor)", 200, lambda: ({}, "cursor")),
                     ("one station, deep pages", 100, lambda: ({"station": "station"},
                                                               "cursor")),
                     ("outcome=FAIL, deep pages", 100, lambda: ({"outcome": "FAIL"}, "cursor")),
                     ("one unit (serial)", 100, lambda: ({"serial": "serial"}, None)),
                     ("since a random day (ascending)", 100, lambda: ({"since": "since"}, None))]
        for name, n, make in scenarios:
            http_ms: list[float] = []
            sql_ms: list[float] = []
            for _ in range(n):
                params, use_cursor = make()
                started, rid, serial, station = random_run()
                q: dict[str, Any] = {"limit": PAGE}
                flt = storage.RunFilter()
                if "station" in params:
                    q["station"] = station
                    flt = storage.RunFilter(station=station)
                if "outcome" in params:
                    q["outcome"] = "FAIL"
                    flt = storage.RunFilter(outcome="FAIL")
                if "serial" in params:
                    q["serial"] = serial
                    flt = storage.RunFilter(serial=serial)
                direction = "desc"
                if "since" in params:
                    q["since"] = iso(started)
                    flt = storage.RunFilter(since=started)
                    direction = "asc"
                after = None
                if use_cursor:
                    q["cursor"] = Cursor(iso(started), rid, "desc").encode()
                    after = (started, rid)
                t = time.perf_counter()
                r = client.get("/runs", params=q)
                http_ms.append(_ms(t))
                r.raise_for_status()
                t = time.perf_counter()
                with db.connection() as conn:
                    rows = storage.list_runs(conn, flt, direction=direction, after=after,
                                             limit=PAGE + 1)
                    conn.commit()
                sql_ms.append(_ms(t))
                assert [x.id for x in rows[:PAGE]] == [x["id"] for x in r.json()["runs"]]
            all_http += http_ms
            all_sql += sql_ms
            print(_row(name, http_ms, sql_ms))
        p95 = _pct(all_http, 95)
        print(f"  all pages: HTTP p95 {p95:.2f} ms (target < 50 ms: "
              f"{'met' if p95 < 50 else 'MISSED'}); bare query p95 {_pct(all_sql, 95):.2f} ms")

        print("a unit's merged history:")
        http_ms, sql_ms = [], []
        stations_per_unit = []
        for _ in range(200):
            serial = random_run()[2]
            t = time.perf_counter()
            r = client.get(f"/units/{serial}")
            http_ms.append(_ms(t))
            r.raise_for_status()
            t = time.perf_counter()
            with db.connection() as conn:
                h = storage.unit_history(conn, serial)
                conn.commit()
            sql_ms.append(_ms(t))
            stations_per_unit.append(len(h.stations))
        print(_row("GET /api/v1/units/{serial} (storage)", http_ms, sql_ms))
        print(f"  units had {statistics.mean(stations_per_unit):.1f} stations on average; "
              f"storage p95 {_pct(sql_ms, 95):.2f} ms (target < 20 ms: "
              f"{'met' if _pct(sql_ms, 95) < 20 else 'MISSED'}), HTTP p95 "
              f"{_pct(http_ms, 95):.2f} ms")

        print("trend of one parameter across the whole fleet (all runs):")
        with db.connection() as conn:
            # Baseline: the same statistics straight from the runs' parameters, the query
            # a trend would be without the daily sums.
            base = []
            for _ in range(3):
                t = time.perf_counter()
                conn.execute("SELECT station_id, date_trunc('week', started_at), count(*), "
                             "avg(value), stddev_samp(value), min(value), max(value) FROM "
                             "run_parameters WHERE param = 'kxx' AND set_id = 0 "
                             "GROUP BY 1, 2").fetchall()
                base.append(_ms(t))
            rows = conn.execute("SELECT count(*) FROM trend_daily WHERE param = 'kxx' "
                                "AND source = 0").fetchone()[0]
            conn.commit()
        scan = f"{rows:,} daily sums of kxx read instead of 1,000,000 run values"
        worst = 0.0
        for label, kw in [("by station and week", {"by": "station", "bucket": "week"}),
                          ("by model and month", {"by": "model", "bucket": "month"}),
                          ("one model, whole fleet, by day", {"by": "fleet", "bucket": "day",
                                                              "model": "IMU-C"})]:
            times = []
            for _ in range(5):
                t = time.perf_counter()
                with db.connection() as conn:
                    tr = storage.trend(conn, "kxx", **kw)
                    conn.commit()
                times.append(_ms(t))
            worst = max(worst, _pct(times, 95))
            print(_row(f"{label} ({tr.n_runs:,} runs, "
                       f"{sum(len(s.points) for s in tr.series):,} points)", times, base))
        t = time.perf_counter()
        r = client.get("/trends", params={"param": "kxx", "by": "model", "bucket": "week"})
        r.raise_for_status()
        print(f"  GET /api/v1/trends by model and week: {_ms(t):.0f} ms; plan: {scan}")
        print(f"  worst trend p95 {worst:.0f} ms (target < 300 ms: "
              f"{'met' if worst < 300 else 'MISSED'})")
    db.close()


# -- pages ---------------------------------------------------------------------------------


def bench_pages(url: str, fleet: FleetProcess) -> None:
    """The engineer's unit page (the station's template over fleet.history), rendered over
    HTTP for a logged-in engineer; baseline: the page's storage query (fleet.storage.
    unit_runs) alone. Target as for the unit history: < 20 ms."""
    from fleet.users import create_user

    rng = random.Random(9)
    password = "bench-engineer-pw"
    db = open_fleet(url, max_size=2)
    with db.connection() as conn:
        conn.execute("DELETE FROM users WHERE username = 'bench-engineer'")
        create_user(conn, "bench-engineer", "engineer", password)
        n_units = conn.execute("SELECT max(id) FROM units").fetchone()[0]
    try:
        with httpx.Client(base_url=fleet.url, timeout=60) as client:
            client.get("/login")
            r = client.post("/login", data={
                "username": "bench-engineer", "password": password, "next": "/",
                "csrf_token": client.cookies.get("srt_login_csrf")})
            assert r.status_code == 303, r.text
            with db.connection() as conn:
                serials = [row[0] for row in conn.execute(
                    "SELECT serial FROM units WHERE id = ANY(%s)",
                    ([rng.randint(1, n_units) for _ in range(200)],))]
            client.get(f"/units/{serials[0]}")
            http_ms, sql_ms, n_runs = [], [], []
            for serial in serials:
                t = time.perf_counter()
                page = client.get(f"/units/{serial}")
                http_ms.append(_ms(t))
                assert page.status_code == 200 and serial in page.text, page.status_code
                t = time.perf_counter()
                with db.connection() as conn:
                    found = storage.unit_runs(conn, serial)
                sql_ms.append(_ms(t))
                n_runs.append(len(found[1]) if found else 0)
            print("the engineer's unit page (/units/{serial}, logged in, HTML):")
            print(_row("GET /units/{serial} (storage)", http_ms, sql_ms))
            print(f"  units had {statistics.mean(n_runs):.1f} runs on average; page p95 "
                  f"{_pct(http_ms, 95):.2f} ms (target < 20 ms: "
                  f"{'met' if _pct(http_ms, 95) < 20 else 'MISSED'}), storage p95 "
                  f"{_pct(sql_ms, 95):.2f} ms")
            home = []
            for _ in range(20):
                t = time.perf_counter()
                client.get("/").raise_for_status()
                home.append(_ms(t))
            print(_row("GET / (the fleet's home: its stations)", home))
            print("the fleet's trends page (/trends, HTML with its chart); baseline the "
                  "storage trend alone:")
            worst = 0.0
            for label, q in [("by station and week", {"by": "station", "bucket": "week"}),
                             ("by model and month", {"by": "model", "bucket": "month"}),
                             ("one station by model, day", {"by": "model", "bucket": "day",
                                                            "station": "line-001"})]:
                http_ms, sql_ms = [], []
                for _ in range(5):
                    t = time.perf_counter()
                    page = client.get("/trends", params={"param": "kxx", **q})
                    http_ms.append(_ms(t))
                    assert page.status_code == 200, page.status_code
                    t = time.perf_counter()
                    with db.connection() as conn:
                        storage.trend(conn, "kxx", **q)
                    sql_ms.append(_ms(t))
                worst = max(worst, _pct(http_ms, 95))
                print(_row(f"GET /trends {label}", http_ms, sql_ms))
            print(f"  worst trends page p95 {worst:.0f} ms (target < 300 ms: "
                  f"{'met' if worst < 300 else 'MISSED'})")
    finally:
        with db.connection() as conn:
            conn.execute("DELETE FROM users WHERE username = 'bench-engineer'")
        db.close()


# -- ingest --------------------------------------------------------------------------------


async def _push_station(client: httpx.AsyncClient, url: str, token: str,
                        bodies: list[bytes], profile: bytes, lat: list[float]) -> None:
    """One station's pushes, one after the other, as its outbox pusher sends them."""
    for i, body in enumerate(bodies):
        files = {"record": ("record.json", body, "application/json"),
                 "profile": ("profile.json", profile, "application/json")}
        t = time.perf_counter()
        r = await client.post(url + "/ingest/v1/runs", files=files,
                              headers={"Authorization": f"Bearer {token}",
                                       "Idempotency-Key": f"fleet-run-{i + 1}"})
        lat.append(_ms(t))
        if r.status_code != 201:
            raise RuntimeError(f"push answered {r.status_code}: {r.text}")


def bench_ingest(url: str, fleet: FleetProcess, sample: dict[str, Any]) -> None:
    base = sample["record"]
    profile = json.dumps(sample["profile"]).encode()
    size = len(json.dumps(base))
    with psycopg.connect(url) as conn:
        units = conn.execute("SELECT serial, model FROM units ORDER BY id LIMIT 5000"
                             ).fetchall()
    stations = [f"ingest-{i}" for i in range(1, INGEST_STATIONS + 1)]
    tokens = {s: create_token(url, s, "push") for s in stations}
    print(f"ingest of full run records ({size / 1024:.0f} kB of JSON each, "
          f"{len(base.get('sequences', []))} sequences) into the 1,000,000-run database:")
    # Baseline: fleet.ingest in this process, one after another, no HTTP (the records
    # encoded beforehand, as for the pushes below).
    db = open_fleet(url, max_size=1)
    t0 = datetime.now(UTC)
    records = [json.dumps(_variant(base, "ingest-base", i + 1, units[i][0],
                                   t0 + timedelta(seconds=i), units[i][1])).encode()
               for i in range(BASELINE_RECORDS)]
    t = time.perf_counter()
    with db.connection() as conn:
        for body in records:
            ingest.store_run(conn, "ingest-base", ingest.parse_push(body, profile))
    base_rate = BASELINE_RECORDS / (time.perf_counter() - t)
    db.close()
    print(f"  baseline: fleet.ingest in-process, one by one: {base_rate:.0f} records/s")

    async def run(server: FleetProcess, first_id: int) -> tuple[float, list[float]]:
        # Each station its own units, as on a line (a unit is on one station at a time).
        bodies = {s: [json.dumps(_variant(base, s, first_id + i,
                                          units[k * INGEST_PER_STATION + i][0],
                                          t0 + timedelta(seconds=first_id + i),
                                          units[k * INGEST_PER_STATION + i][1])).encode()
                      for i in range(INGEST_PER_STATION)] for k, s in enumerate(stations)}
        lat: list[float] = []
        limits = httpx.Limits(max_connections=INGEST_STATIONS * 2)
        async with httpx.AsyncClient(timeout=60, limits=limits) as client:
            t = time.perf_counter()
            await asyncio.gather(*(
                _push_station(client, server.url, tokens[s], bodies[s], profile, lat)
                for s in stations))
            return time.perf_counter() - t, lat

    n = INGEST_STATIONS * INGEST_PER_STATION
    for processes, first_id in ((1, 1), (2, 1 + INGEST_PER_STATION)):
        server = fleet if processes == 1 else FleetProcess(url, free_port(), "--processes",
                                                           str(processes)).start()
        try:
            elapsed, lat = asyncio.run(run(server, first_id))
        finally:
            if server is not fleet:
                server.stop()
        rate = n / elapsed
        print(f"  {n} records from {INGEST_STATIONS} stations at once, POST /ingest/v1/runs, "
              f"{processes} server process(es): {rate:.0f} records/s (target >= 200: "
              f"{'met' if rate >= 200 else 'MISSED'}; {rate / base_rate:.2f}x the baseline); "
              f"request p50 {statistics.median(lat):.1f} ms, p95 {_pct(lat, 95):.1f} ms")
    # With the recording (the bytes a station sends for a full run of this profile).
    rec_bytes = sample["recording"]
    t = time.perf_counter()
    with httpx.Client(timeout=120) as client:
        for i in range(20):
            rec = _variant(base, stations[0], 10_000 + i, base["serial"],
                           t0 + timedelta(hours=1, seconds=i))
            r = client.post(fleet.url + "/ingest/v1/runs", headers={
                "Authorization": f"Bearer {tokens[stations[0]]}"}, files={
                "record": ("record.json", json.dumps(rec).encode(), "application/json"),
                "profile": ("profile.json", profile, "application/json"),
                "recording": ("run.npz", rec_bytes, "application/octet-stream")},
                data={"recording_sha256": hashlib.sha256(rec_bytes).hexdigest()})
            r.raise_for_status()
    el = time.perf_counter() - t
    print(f"  with a {len(rec_bytes) / 1e6:.1f} MB recording each, one station: "
          f"{20 / el:.1f} runs/s ({20 * len(rec_bytes) / 1e6 / el:.0f} MB/s, checked and "
          "stored)")
    _remove_ingested(url, [*stations, "ingest-base"])


def _remove_ingested(url: str, stations: list[str]) -> None:
    """Leave the benchmark database as generated (1,000,000 runs) for the next run."""
    with psycopg.connect(url) as conn:
        ids = "SELECT id FROM stations WHERE name = ANY(%s)"
        runs = f"SELECT id FROM runs WHERE station_id IN ({ids})"
        conn.execute(f"DELETE FROM run_parameters WHERE run_id IN ({runs})", (stations,))
        conn.execute(f"DELETE FROM trend_daily WHERE station_id IN ({ids})", (stations,))
        conn.execute(f"DELETE FROM recordings WHERE run_id IN ({runs})", (stations,))
        conn.execute(f"DELETE FROM runs WHERE station_id IN ({ids})", (stations,))
        conn.execute("DELETE FROM stations WHERE name = ANY(%s)", (stations,))
        conn.execute("DELETE FROM tokens WHERE name = ANY(%s)", (stations,))
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("VACUUM (ANALYZE) runs")


# -- re-processing ---------------------------------------------------------------------------

REPROCESS_RUNS = 12
REPROCESS_MODEL = "BENCH-RP"


def _recordings() -> list[bytes]:
    """REPROCESS_RUNS simulated Table 1 runs at 1000 Hz (navigation grade), cached."""
    from station.recording import recording_to_bytes
    from station.sim.physics.scenario import ScenarioConfig, simulate_run

    cache = fleet_data.bench_dir() / "reprocess"
    cache.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(1, REPROCESS_RUNS + 1):
        f = cache / f"run-{i}.npz"
        if not f.is_file():
            rec, _ = simulate_run(ScenarioConfig(grade="navigation", seed=i,
                                                 serial=f"SN-RP-{i:03d}"))
            f.write_bytes(recording_to_bytes(rec))
        out.append(f.read_bytes())
    return out


def _workers(url: str, n: int) -> tuple[float, float]:
    """Seconds for `n` `fleet worker` processes to finish one batch of every run: from
    their start (imports included), and from the first claim to the last result."""
    import subprocess

    from tests.fleet_support import CLI

    with psycopg.connect(url, autocommit=True) as conn:
        from fleet import jobs

        batch = jobs.queue_batch(conn, model=REPROCESS_MODEL, since=None)
    t = time.perf_counter()
    procs = [subprocess.Popen([*CLI, "fleet", "worker", "--database", url, "--exit-when-idle",
                               "--poll-s", "0.2", "--name", f"bench-{i}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i in range(n)]
    for p in procs:
        _, err = p.communicate(timeout=1800)
        if p.returncode != 0:
            raise RuntimeError(f"fleet worker failed: {err}")
    elapsed = time.perf_counter() - t
    with psycopg.connect(url) as conn:
        p_ = jobs.progress(conn, batch.id)
        span = conn.execute("SELECT extract(epoch FROM max(finished_at) - min(started_at)) "
                            "FROM reprocess_jobs WHERE batch_id = %s", (batch.id,)).fetchone()[0]
    if p_.done != batch.total:
        raise RuntimeError(f"batch {batch.id}: {p_}")
    return elapsed, float(span)


def bench_reprocess(cluster: Any) -> None:
    from fleet.worker import reprocess_recording
    from station.config import load_profile

    recordings = _recordings()
    profile = load_profile().as_dict()
    n = len(recordings)
    print(f"re-processing {n} recorded Table 1 runs (1000 Hz, "
          f"{sum(map(len, recordings)) / n / 1e6:.0f} MB each):")
    # Baseline: one process solving the same recordings from memory, no database, no queue.
    t = time.perf_counter()
    for i, data in enumerate(recordings):
        reprocess_recording(data, profile, f"recording {i + 1}")
    base = n / (time.perf_counter() - t)
    print(f"  baseline, one process, no database: {base:.2f} runs/s")
    name = "fleet_reprocess_bench"
    cluster.drop_database(name)
    url = cluster.create_database(name)
    db = open_fleet(url, max_size=1)
    try:
        from tests.fleet_support import T0, record

        with db.connection() as conn:
            for i, data in enumerate(recordings, start=1):
                rec = record(i, f"SN-RP-{i:03d}", "bench-rp", T0 + timedelta(hours=i),
                             model=REPROCESS_MODEL)
                ingest.store_run(conn, "bench-rp", ingest.parse_push(
                    json.dumps(rec).encode(), json.dumps(profile).encode(), data))
    finally:
        db.close()
    for workers in (1, 2):
        el, span = _workers(url, workers)
        rate = n / span
        print(f"  {workers} fleet worker process(es): {rate:.2f} runs/s from the first claim "
              f"to the last result, {rate / workers:.2f} per worker ({rate / base:.2f}x the "
              f"baseline, {rate / workers / base:.2f}x per worker); {n / el:.2f} runs/s "
              f"counting the processes' start")
    cluster.drop_database(name)


# -- main ----------------------------------------------------------------------------------


def main() -> None:
    cluster = fleet_data.start_cluster()
    try:
        url = fleet_data.ensure_data(cluster, fleet_data.n_runs_wanted())
        with psycopg.connect(url) as conn:
            n = conn.execute("SELECT count(*) FROM runs").fetchone()[0]
        print(f"fleet data: {n:,} runs on {fleet_data.N_STATIONS} stations")
        sample = sample_run()
        reader = create_token(url, "bench-reader", "read")
        with FleetProcess(url, free_port()) as fleet:
            bench_reads(url, fleet, reader)
            bench_pages(url, fleet)
            bench_ingest(url, fleet, sample)
        with psycopg.connect(url) as conn:
            conn.execute("DELETE FROM tokens WHERE name = 'bench-reader'")
        bench_reprocess(cluster)
    finally:
        cluster.stop()

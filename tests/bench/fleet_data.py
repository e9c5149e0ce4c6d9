"""Bulk data for the fleet benchmarks: 200 stations and 1,000,000 runs in PostgreSQL by COPY.

The cluster lives in var/fleet-bench/ (or $SRT_FLEET_BENCH_DIR) and is kept between runs:
generating takes a few minutes, reusing it seconds. $SRT_FLEET_BENCH_FRESH=1 generates
again. Settings are the defaults that matter for honest figures (fsync and synchronous
commit on), with more memory than a test cluster.

Each bulk run has a record of the station's shape (summary fields, unit, limits, reasons
and a 24-parameter coefficient set with verdicts; no per-sequence detail, which only
GET /runs/{id} reads, so the listing and trend figures do not depend on it), its
run_parameters rows and daily trend sums (the same values), and a profile reference. A
station calibrates mostly one product model (90 % of its runs), as a line is set up for a
product; a unit has four runs on average, usually on several stations of its model. Records are
written in canonical JSON, so the text's sha256 is the record's content key.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import re
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import psycopg

from fleet.db import open_fleet
from fleet.ingest import canonical_sha256
from station.srt.params import GROUP_OF, PARAM_NAMES
from tests.pgcluster import PgCluster

REPO = Path(__file__).resolve().parents[2]
N_STATIONS = 200
N_RUNS = 1_000_000
N_UNITS = 250_000
MODELS = ("IMU-A", "IMU-B", "IMU-C", "IMU-N", "IMU-T")
T0 = datetime(2025, 1, 6, tzinfo=UTC)  # a Monday
# Half a year of a 200-station factory: about 27 runs per station and day (a Table 1 run
# takes some 9 minutes of station time).
SPAN_S = 182 * 86400
# _2: records of the API's whole shape (app/api/schemas.py), which /api/v1 validates since
# the fleet serves the station's router; data generated for the first name are not reused.
DATABASE = "fleet_bench_2"
BENCH_SETTINGS = {
    "shared_buffers": "'1GB'", "work_mem": "'64MB'", "maintenance_work_mem": "'1GB'",
    "max_wal_size": "'8GB'", "checkpoint_timeout": "'30min'",
    "max_parallel_workers_per_gather": "2", "effective_cache_size": "'8GB'",
}


def bench_dir() -> Path:
    return Path(os.environ.get("SRT_FLEET_BENCH_DIR", REPO / "var" / "fleet-bench"))


def start_cluster() -> PgCluster:
    cluster = PgCluster(bench_dir(), settings=BENCH_SETTINGS)
    cluster.start()
    return cluster


def _exists(cluster: PgCluster, name: str) -> bool:
    with psycopg.connect(cluster.url()) as conn:
        return conn.execute("SELECT 1 FROM pg_database WHERE datname = %s",
                            (name,)).fetchone() is not None


def n_runs_wanted() -> int:
    """N_RUNS, or fewer for a quick look: $SRT_FLEET_BENCH_RUNS (the figures say the size)."""
    return int(os.environ.get("SRT_FLEET_BENCH_RUNS", N_RUNS))


def ensure_data(cluster: PgCluster, n_runs: int = N_RUNS) -> str:
    """The URL of the benchmark database, generated unless already there (complete)."""
    url = cluster.url(DATABASE)
    fresh = os.environ.get("SRT_FLEET_BENCH_FRESH") == "1"
    if _exists(cluster, DATABASE) and not fresh:
        with psycopg.connect(url) as conn:
            done = conn.execute("SELECT to_regclass('bench_complete')").fetchone()[0]
            n = conn.execute("SELECT count(*) FROM runs").fetchone()[0] if done else 0
        if done and n >= n_runs:
            print(f"reusing {n:,} runs in {bench_dir()} (SRT_FLEET_BENCH_FRESH=1 regenerates)")
            return url
    cluster.drop_database(DATABASE)
    cluster.create_database(DATABASE)
    open_fleet(url, max_size=1).close()
    generate(url, n_runs)
    return url


# -- generation -----------------------------------------------------------------------------


def _record_format() -> str:
    """Canonical JSON of a run record with fields marked NUL NAME NUL (SERIAL, V0, ...)."""
    params = [{"name": p, "group": GROUP_OF[p].key, "unit": GROUP_OF[p].unit,
               "value": f"#V{i}#", "sigma": f"#S{i}#",
               "limit": 300.0 * GROUP_OF[p].display_scale,
               "sigma_limit": 50.0 * GROUP_OF[p].display_scale, "verdict": f"@D{i}@",
               "reason": "@R" + str(i) + "@"} for i, p in enumerate(PARAM_NAMES)]
    rec = {
        "id": "#ID#", "serial": "@SERIAL@", "model": "@MODEL@", "station": "@STATION@",
        "operator": "@OPERATOR@", "status": "@STATUS@", "outcome": "@OUTCOME@",
        "started_at": "@STARTED@", "ended_at": "@ENDED@",
        "profile": {"name": "default", "version": 3}, "software_version": "0.1.0",
        "record_version": 2, "unit": {"serial": "@SERIAL@", "model": "@MODEL@"},
        "config_hash": "@CFG@", "reasons": "#REASONS#", "aborted_by": None,
        "duration_s": 540.0, "sample_rate_hz": 1000.0, "resumed_count": 0,
        "sequences_reused": 0, "sequences": [], "station_site": None,
        "site": {"latitude_deg": 45.0, "height_m": 200.0}, "limits_version": None,
        "limits": {}, "limits_error": None, "fixture": None, "coefficients_in": None,
        "result": None,
        "coefficient_set": {"id": "#ID#", "run_id": "#ID#", "kind": "solved", "values": {},
                            "parameters": params, "checks": [], "passed": "#PASSED#",
                            "created_at": "@ENDED@", "approved_by": None,
                            "approved_at": None},
    }
    text = json.dumps(rec, sort_keys=True, separators=(",", ":"))
    text = re.sub(r'"#(\w+)#"', "\x00\\1\x00", text)
    return re.sub(r"@(\w+)@", "\x00\\1\x00", text)


def _iso(t: datetime) -> str:
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _template_parts(fmt: str) -> tuple[list[str], list[str]]:
    """`fmt` split into literal text and field names: lit0 f0 lit1 f1 ... litN."""
    pieces = fmt.split("\x00")
    return pieces[0::2], pieces[1::2]


POOL = 1024  # distinct values per model and parameter


def _blocks(n_runs: int, block: int = 10_000) -> Iterator[tuple[bytes, bytes]]:
    """COPY text blocks (runs, run_parameters) of `block` runs each, in time order.

    Parameter values are drawn from a pool of POOL values per model and parameter,
    formatted once (formatting 48 floats per run would dominate the generation time)."""
    rng = np.random.default_rng(12)
    lits, names = _template_parts(_record_format())
    n_par = len(PARAM_NAMES)
    scale = np.array([GROUP_OF[p].display_scale for p in PARAM_NAMES])
    # pools[m][k]: POOL (value text, sigma text) of parameter k for model m.
    pools = []
    for m in range(len(MODELS)):
        v = (rng.normal(0.0, 40.0, (POOL, n_par)) + (m - 2) * 5.0) * scale
        sg = np.abs(rng.normal(3.0, 0.5, (POOL, n_par))) * scale
        pools.append([[(repr(float(v[i, k])), repr(float(sg[i, k]))) for i in range(POOL)]
                      for k in range(n_par)])
    unit_model = _unit_models()
    station_runs = np.zeros(N_STATIONS + 1, dtype=np.int64)
    t_offsets = np.sort(rng.uniform(0, SPAN_S, n_runs))
    value_keys = [(f"V{k}", f"S{k}", f"D{k}", f"R{k}") for k in range(n_par)]
    for start in range(0, n_runs, block):
        n = min(block, n_runs - start)
        units = rng.integers(1, N_UNITS + 1, n).tolist()
        # Station s calibrates model (s - 1) % 5 mostly: one of its model's stations, or any.
        own = (rng.integers(0, N_STATIONS // len(MODELS), n) * len(MODELS)
               + unit_model[units]) % N_STATIONS + 1
        stations = np.where(rng.random(n) < 0.9, own, rng.integers(1, N_STATIONS + 1, n)
                            ).tolist()
        u = rng.random(n)
        outcomes = np.where(u < 0.90, 0, np.where(u < 0.98, 1, 2)).tolist()
        picks = rng.integers(0, POOL, (n, n_par)).tolist()
        runs_out: list[str] = []
        par_out: list[str] = []
        for j in range(n):
            st = stations[j]
            station_runs[st] += 1
            t = float(t_offsets[start + j])
            started = _iso(T0 + timedelta(seconds=t))
            ended = _iso(T0 + timedelta(seconds=t + 600.0))
            unit = units[j]
            m = int(unit_model[unit])
            model = MODELS[m]
            oc = outcomes[j]
            outcome = ("PASS", "FAIL", "ABORTED")[oc]
            status = "aborted" if oc == 2 else "finished"
            passed = oc == 0
            sid = int(station_runs[st])
            f = {"ID": str(sid), "SERIAL": f"SN-{unit:07d}", "MODEL": model,
                 "STATION": f"line-{st:03d}", "OPERATOR": f"op{unit % 40}",
                 "STATUS": status, "OUTCOME": outcome, "STARTED": started, "ENDED": ended,
                 "CFG": f"cfg{st}",
                 "REASONS": "[]" if passed else '["kxx error exceeds the limit"]',
                 "PASSED": "true" if passed else "false"}
            pool = pools[m]
            pick = picks[j]
            run_id = start + j + 1  # identity values follow COPY order in a fresh table
            head = f"{run_id}\t0\t"
            tail = f"\t{started}\t{st}\t{unit}\t{model}\t"
            for k, (vs, ss, ds, rs) in enumerate(value_keys):
                val, sig = pool[k][pick[k]]
                verdict = "fail" if k == 0 and not passed else "pass"
                f[vs], f[ss], f[ds] = val, sig, verdict
                f[rs] = "within limits" if verdict == "pass" else "over limit"
                par_out.append(f"{head}{PARAM_NAMES[k]}{tail}{val}\t{sig}\t{verdict}\n")
            out = [""] * (len(lits) + len(names))
            out[0::2] = lits
            out[1::2] = [f[name] for name in names]
            record = "".join(out)
            sha = hashlib.sha256(record.encode()).hexdigest()
            runs_out.append(
                f"{st}\t{sid}\t{unit}\t{model}\t{status}\t{outcome}\t"
                f"op{unit % 40}\t{started}\t{ended}\tdefault\t3\t\\N\t0.1.0\t2\t"
                f"{'t' if passed else 'f'}\t{record}\t{sha}\t\\N\t\\N\n")
        yield "".join(runs_out).encode(), "".join(par_out).encode()


def _unit_models() -> np.ndarray:
    return np.random.default_rng(13).integers(0, len(MODELS), N_UNITS + 1)


def check_canonical() -> None:
    """The generator's record text is canonical JSON (its sha256 is the content key)."""
    runs_block, _ = next(_blocks(3, block=3))
    for line in runs_block.decode().splitlines():
        text = line.split("\t")[15]
        assert canonical_sha256(json.loads(text)) == hashlib.sha256(text.encode()).hexdigest()


_RUN_COLUMNS = ("station_id, station_run_id, unit_id, model, status, outcome, operator, "
                "started_at, ended_at, profile_name, profile_version, profile_sha256, "
                "software_version, record_version, passed, record, record_sha256, "
                "recording_sha256, idempotency_key")
_PARAM_COLUMNS = "run_id, set_id, param, started_at, station_id, unit_id, model, value, " \
                 "sigma, verdict"


def _copy_worker(url: str, sql: str, blocks: queue.Queue, errors: list) -> None:
    try:
        with psycopg.connect(url, autocommit=True) as conn, conn.cursor() as cur:
            conn.execute("SET synchronous_commit = off")
            while (block := blocks.get()) is not None:
                with conn.transaction(), cur.copy(sql) as cp:
                    cp.write(block)
    except BaseException as e:  # reported by the main thread
        errors.append(e)
        while blocks.get() is not None:  # let the producer finish
            pass


def generate(url: str, n_runs: int) -> None:
    check_canonical()
    t0 = time.perf_counter()
    with psycopg.connect(url, autocommit=True) as conn:
        # Secondary indexes and run_parameters' keys are built once after the load (far
        # faster than maintained row by row, and a foreign key checked per row would be
        # the slowest part); their definitions are the migration's, read from the catalog.
        indexes = conn.execute(
            "SELECT indexname, indexdef FROM pg_indexes WHERE tablename IN "
            "('runs', 'run_parameters') AND indexname NOT LIKE '%%pkey' "
            "AND indexname NOT LIKE '%%_key'").fetchall()
        constraints = conn.execute(
            "SELECT conname, pg_get_constraintdef(oid) FROM pg_constraint WHERE "
            "conrelid = 'run_parameters'::regclass ORDER BY contype DESC").fetchall()
        for name, _ in indexes:
            conn.execute(f'DROP INDEX "{name}"')
        for name, _ in constraints:
            conn.execute(f'ALTER TABLE run_parameters DROP CONSTRAINT "{name}"')
        unit_model = _unit_models()
        with conn.transaction():
            conn.execute("INSERT INTO stations (name, created_at) SELECT "
                         "'line-' || lpad(i::text, 3, '0'), %s FROM generate_series(1, %s) i",
                         (T0, N_STATIONS))
            with conn.cursor().copy("COPY units (serial, model, created_at) FROM STDIN") as cp:
                cp.write("".join(f"SN-{u:07d}\t{MODELS[unit_model[u]]}\t{_iso(T0)}\n"
                                 for u in range(1, N_UNITS + 1)).encode())
        # Python formats the next blocks while two PostgreSQL sessions load the last ones.
        to_runs: queue.Queue = queue.Queue(maxsize=2)
        to_params: queue.Queue = queue.Queue(maxsize=2)
        errors: list[BaseException] = []
        workers = [threading.Thread(target=_copy_worker, args=(
                       url, f"COPY runs ({_RUN_COLUMNS}) FROM STDIN", to_runs, errors)),
                   threading.Thread(target=_copy_worker, args=(
                       url, f"COPY run_parameters ({_PARAM_COLUMNS}) FROM STDIN", to_params,
                       errors))]
        for w in workers:
            w.start()
        done = 0
        for runs_block, params_block in _blocks(n_runs):
            to_runs.put(runs_block)
            to_params.put(params_block)
            done += runs_block.count(b"\n")
            if done % 100_000 == 0:
                print(f"  {done:,} runs: {time.perf_counter() - t0:.0f} s", flush=True)
            if errors:
                break
        to_runs.put(None)
        to_params.put(None)
        for w in workers:
            w.join()
        if errors:
            raise errors[0]
        t1 = time.perf_counter()
        conn.execute(
            "INSERT INTO trend_daily (param, source, day, station_id, model, n, sum, sumsq, "
            "min, max, n_sigma, sum_sigma) SELECT param, 0, (started_at AT TIME ZONE 'UTC')"
            "::date, station_id, coalesce(model, ''), count(*), sum(value), "
            "sum(value * value), min(value), max(value), count(sigma), coalesce(sum(sigma), 0) "
            "FROM run_parameters WHERE set_id = 0 AND value IS NOT NULL GROUP BY 1, 2, 3, 4, 5")
        print(f"  daily trend sums: {time.perf_counter() - t1:.0f} s", flush=True)
        t1 = time.perf_counter()
        for name, ddl in constraints:
            conn.execute(f'ALTER TABLE run_parameters ADD CONSTRAINT "{name}" {ddl}')
        for _, ddl in indexes:
            conn.execute(ddl)
        print(f"  keys and indexes: {time.perf_counter() - t1:.0f} s", flush=True)
        t1 = time.perf_counter()
        for table in ("runs", "run_parameters", "trend_daily", "units", "stations"):
            conn.execute(f"VACUUM (ANALYZE) {table}")
        conn.execute("CREATE TABLE bench_complete (at timestamptz DEFAULT now())")
        print(f"  vacuum and analyze: {time.perf_counter() - t1:.0f} s", flush=True)
        size = conn.execute("SELECT pg_size_pretty(pg_database_size(current_database()))"
                            ).fetchone()[0]
    print(f"generated {n_runs:,} runs on {N_STATIONS} stations in "
          f"{time.perf_counter() - t0:.0f} s; database {size}", flush=True)

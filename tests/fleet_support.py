"""Helpers of the fleet tests: records, tokens, a fleet server process, copies of stored
runs, and a TCP relay that cuts an exchange where a crash would."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx

from station.srt.params import GROUP_OF, PARAM_NAMES

CLI = [sys.executable, "-m", "station.cli"]
T0 = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)  # a Monday


def stamp(t: datetime) -> str:
    return t.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


async def calibrate_sim(db: Any, station: str, serial: str, seed: int = 3) -> int:
    """One real calibration by `station` on the simulator: Table 1 with short windows, a
    PASS in about 9 s of wall time. Returns the run id."""
    from station.config import load_profile, profile_with
    from station.runner.sim import build_sim_station

    profile = profile_with(load_profile(), **{"windows.length_s": 2.0,
                                              "motion.settle_s": 0.5})
    service = await build_sim_station(db, profile, grade="navigation", seed=seed, speed=50.0,
                                      sample_rate_hz=200.0, station_name=station)
    await service.start()
    try:
        run_id = await service.start_run(serial, "alice")
        outcome = await service.wait(run_id)
    finally:
        await service.stop()
    assert outcome.outcome == "PASS", outcome.reasons
    return run_id


def record(run_id: int, serial: str, station: str | None, started: datetime, *,
           outcome: str = "PASS", model: str = "IMU-A", operator: str = "alice",
           values: dict[str, float] | None = None) -> dict[str, Any]:
    """A run record of the station's shape (station.mes.records.run_record), with a
    coefficient set whose parameter `p` has value values.get(p, 1e-6)."""
    values = values or {}
    params = [{"name": p, "group": GROUP_OF[p].key, "unit": GROUP_OF[p].unit,
               "value": values.get(p, 1e-6), "sigma": 1e-7, "limit": None,
               "sigma_limit": None, "verdict": "no_limit", "reason": "no limit"}
              for p in PARAM_NAMES]
    return {
        "id": run_id, "serial": serial, "model": model, "station": station,
        "operator": operator, "status": "aborted" if outcome == "ABORTED" else "finished",
        "outcome": outcome, "started_at": stamp(started),
        "ended_at": stamp(started + timedelta(minutes=10)),
        "profile": {"name": "default", "version": 1}, "software_version": "0.1.0",
        "record_version": 2, "unit": {"serial": serial, "model": model},
        "station_site": None, "site": {"latitude_deg": 45.0}, "config_hash": "c0ffee",
        "limits_version": None, "limits": {}, "limits_error": None,
        "reasons": [], "aborted_by": None, "fixture": None, "duration_s": 600.0,
        "sample_rate_hz": 200.0, "resumed_count": 0, "sequences_reused": 0,
        "coefficients_in": None, "result": None, "sequences": [],
        "coefficient_set": None if outcome == "ABORTED" else {
            "id": run_id, "run_id": run_id, "kind": "solved", "values": {},
            "parameters": params, "checks": [], "passed": outcome == "PASS",
            "created_at": stamp(started + timedelta(minutes=10)), "approved_by": None,
            "approved_at": None},
    }


def record_bytes(rec: dict[str, Any]) -> bytes:
    return json.dumps(rec).encode()


def create_token(url: str, name: str, scope: str) -> str:
    """A fleet token, made in this process (the CLI's own test runs it as a command)."""
    import psycopg

    from fleet import tokens

    with psycopg.connect(url) as conn:
        _, secret = tokens.create_token(conn, name, scope)
    return secret


def cli_token(url: str, name: str, scope: str) -> dict[str, Any]:
    """`srt-station fleet token create NAME --scope S --json` as a user runs it."""
    p = subprocess.run([*CLI, "fleet", "token", "create", name, "--scope", scope,
                        "--database", url, "--json"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


class FleetProcess:
    """`srt-station fleet serve` in a process of its own, on a fixed port (so a restart
    after a kill is found where the stations expect it)."""

    def __init__(self, database_url: str, port: int, *args: str) -> None:
        self.database_url = database_url
        self.port = port
        self.args = args
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30.0) -> FleetProcess:
        # stderr into a file, not a pipe nobody reads: a long traceback would fill the
        # pipe and block the server mid-request.
        self.log = tempfile.TemporaryFile("w+")  # noqa: SIM115 (closed by stop)
        self.proc = subprocess.Popen(
            [*CLI, "fleet", "serve", "--database", self.database_url, "--port",
             str(self.port), *self.args], stdout=subprocess.DEVNULL, stderr=self.log,
            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.log.seek(0)
                raise RuntimeError(f"fleet serve exited: {self.log.read()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise RuntimeError("fleet serve did not answer in time")

    def kill(self) -> None:
        """SIGKILL: no shutdown of any kind."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()
        if self.proc is not None:
            self.log.close()
        self.proc = None

    def __enter__(self) -> FleetProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def clone_run(db_path: str | Path, run_id: int, serial: str) -> int:
    """A copy of stored run `run_id` (raw data, sequences, coefficient sets) as a run of
    unit `serial`, in the same station database: more real runs without calibrating each."""
    con = sqlite3.connect(db_path, isolation_level=None)
    try:
        con.execute("BEGIN IMMEDIATE")

        def copy(table: str, where: str, args: tuple, replace: dict[str, Any]) -> int:
            cols = [r[1] for r in con.execute(f"PRAGMA table_info({table})") if r[1] != "id"]
            select = ", ".join("?" if c in replace else f'"{c}"' for c in cols)
            values = [replace[c] for c in cols if c in replace]
            quoted = ", ".join(f'"{c}"' for c in cols)
            cur = con.execute(f"INSERT INTO {table} ({quoted}) SELECT {select} FROM {table} "
                              f"WHERE {where} ORDER BY id", (*values, *args))
            return int(cur.lastrowid)

        model = con.execute("SELECT u.model FROM runs r JOIN units u ON u.id = r.unit_id "
                            "WHERE r.id = ?", (run_id,)).fetchone()[0]
        unit_id = int(con.execute("INSERT INTO units (serial, model) VALUES (?, ?)",
                                  (serial, model)).lastrowid)
        new = copy("runs", "id = ?", (run_id,), {"unit_id": unit_id})
        copy("sequence_results", "run_id = ?", (run_id,), {"run_id": new})
        copy("raw_chunks", "run_id = ?", (run_id,), {"run_id": new})
        copy("coefficient_sets", "run_id = ?", (run_id,), {"run_id": new, "unit_id": unit_id})
        con.execute("COMMIT")
        return new
    finally:
        con.close()


class Relay:
    """A TCP relay on loopback in front of a server, which can stop the first exchange at a
    chosen moment, as a crash would:

    - `cut_request_after=N`: forward only the first N bytes the client sends, then hold;
    - `hold_response=True`: forward the whole request, but hold the server's answer (the
      server has done its work; the client has not heard of it).

    `reached` is set at that moment. `release()` closes every relayed connection; later
    connections are relayed whole.
    """

    def __init__(self, target_port: int, *, cut_request_after: int | None = None,
                 hold_response: bool = False) -> None:
        self.target_port = target_port
        self.cut_request_after = cut_request_after
        self.hold_response = hold_response
        self.reached = threading.Event()
        self._armed = cut_request_after is not None or hold_response
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._listener.getsockname()[1])
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), 5)
            except OSError:
                client.close()
                continue
            with self._lock:
                armed, self._armed = self._armed, False
                self._socks += [client, upstream]
            threading.Thread(target=self._pump, args=(client, upstream, armed, True),
                             daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, armed, False),
                             daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, armed: bool,
              request: bool) -> None:
        sent = 0
        holding = False
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                return
            if not data:
                with contextlib.suppress(OSError):
                    dst.shutdown(socket.SHUT_WR)
                return
            if holding:
                continue
            if armed and request and self.cut_request_after is not None:
                room = self.cut_request_after - sent
                if len(data) >= room:
                    with contextlib.suppress(OSError):
                        dst.sendall(data[:max(room, 0)])
                    holding = True
                    self.reached.set()
                    continue
            if armed and not request and self.hold_response:
                holding = True
                self.reached.set()
                continue
            try:
                dst.sendall(data)
            except OSError:
                return
            sent += len(data)

    def release(self) -> None:
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def close(self) -> None:
        self.release()
        self._listener.close()


def tiny_recording(serial: str) -> bytes:
    """A valid recording (one Table 1 sequence of zeros, 4 s at 100 Hz) of unit `serial`."""
    import numpy as np

    from station.recording import Recording, SequenceRecord, Site, recording_to_bytes
    from station.srt.sequences import SEQUENCES

    t = np.arange(1, 401) / 100.0
    seq = SequenceRecord("s0", SEQUENCES["1"], 30.0, (0.0, 1.0), (3.0, 4.0), t,
                         np.zeros((400, 3)), np.zeros((400, 3)))
    return recording_to_bytes(Recording(Site(45.0), 100.0, serial, (seq,)))


SERIAL = "SN-TWIN"


def make_twin_stations(root: Path) -> dict[str, Path]:
    """Two stations' databases in `root`, each having calibrated unit SERIAL once."""
    from station.store import open_database

    out = {}
    for name in ("line-1", "line-2"):
        path = root / f"{name}.db"
        db = open_database(path)
        try:
            asyncio.run(calibrate_sim(db, name, SERIAL))
        finally:
            db.close()
        out[name] = path
    return out


def copy_db(src: Path, dst_dir: Path) -> Path:
    dst = dst_dir / src.name
    shutil.copyfile(src, dst)
    return dst



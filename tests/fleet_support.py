"""Helpers of the fleet tests: records, a fleet server process, fleet tokens."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx

from station.srt.params import GROUP_OF, PARAM_NAMES

CLI = [sys.executable, "-m", "station.cli"]
T0 = datetime(2026, 3, 2, 8, 0, tzinfo=UTC)  # a Monday


def stamp(t: datetime) -> str:
    return t.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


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
        "reasons": [], "sequences": [],
        "coefficient_set": None if outcome == "ABORTED" else {
            "id": run_id, "run_id": run_id, "kind": "solved", "values": {},
            "parameters": params, "checks": [], "passed": outcome == "PASS"},
    }


def record_bytes(rec: dict[str, Any]) -> bytes:
    return json.dumps(rec).encode()


def create_token(url: str, name: str, scope: str) -> str:
    p = subprocess.run([*CLI, "fleet", "token", "create", name, "--scope", scope,
                        "--database", url, "--json"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)["token"]


class FleetProcess:
    """`srt-station fleet serve` in a process of its own, on a fixed port (so a restart
    after a kill is found where the stations expect it)."""

    def __init__(self, database_url: str, port: int) -> None:
        self.database_url = database_url
        self.port = port
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30.0) -> FleetProcess:
        self.proc = subprocess.Popen(
            [*CLI, "fleet", "serve", "--database", self.database_url, "--port",
             str(self.port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"fleet serve exited: {self.proc.stderr.read()}")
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
            for stream in (self.proc.stdout, self.proc.stderr):
                if stream is not None:
                    stream.close()
        self.proc = None

    def __enter__(self) -> FleetProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

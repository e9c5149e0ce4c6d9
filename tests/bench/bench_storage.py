"""Raw data on disk: bytes per sample and the writer thread's CPU, at 1 kHz KVH.

One full default-profile run of a navigation-grade unit (station.sim.physics, 17
sequences), encoded as the KVH packets the simulated IMU sends and decoded by the reader's
decoding, is written chunk by chunk (one second, one transaction each, as the recorder
does) through the database's writer thread into a fresh SQLite file, twice in the same
run: in today's format (station.store.raw: the packets compressed) and in the first
format (float64 arrays as .npz beside the packets: the baseline). Figures:

- bytes per sample: the database file (after a checkpoint) over the samples stored;
  target <= 40 (the first format: about 110).
- writer CPU: the writer thread's CPU time (time.thread_time inside its jobs) per second
  of IMU data, scaled to 8 slots at 1 kHz; target <= 10 % of one core.
- the recording file (the download, `db export`, the fleet push) per sample, and the
  fleet's bytes per run and per year of a line of 8 slots (6.5 units an hour each, two
  shifts, 250 days).
"""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from fleet.storage import pack_recording
from station.config import load_profile
from station.imu.settings import ImuSettings
from station.recording import recording_to_bytes
from station.sim.physics import ScenarioConfig, simulate_run
from station.store import open_database
from station.store import raw as raw_store
from tests.stored_runs import add_first_format_chunk, imu_packets, new_run

RATE = 1000.0
SLOTS = 8
#: A slot's throughput on the line (issue 20): 6.5 units an hour, two shifts, 250 days.
UNITS_PER_HOUR = 6.5
IMU = ImuSettings(port="bench", sample_rate_hz=RATE)


def _chunks(rec):  # -> list of (seq_key, first index, arrays, packets)
    out = []
    size = IMU.make_codec().packet_size
    step = int(RATE)
    for s in rec.sequences:
        clock0 = round(float(s.t[0]) * RATE) - 1
        packets, arrays = imu_packets(IMU, s.dtheta, s.dv, clock0)
        for i in range(0, len(s.t), step):
            n = min(step, len(s.t) - i)
            out.append((s.key, clock0 + i, {k: v[i:i + n] for k, v in arrays.items()},
                        packets[i * size:(i + n) * size]))
    return out


def _store(path: Path, chunks, first_format: bool) -> tuple[float, int]:
    """Writer CPU seconds and file bytes for all chunks written to a new database."""
    db = open_database(path)
    try:
        with db.write() as conn:
            from station.store import runs as runs_store

            run_id = runs_store.create_run(conn, new_run("BENCH-1", sample_rate_hz=RATE))

        def job(key, first, arrays, packets):
            def write(conn):
                if first_format:
                    add_first_format_chunk(conn, run_id=run_id, seq_key=key, attempt=1,
                                           first_sample_index=first, arrays=arrays,
                                           packets=packets)
                else:
                    raw_store.add_chunk(conn, run_id=run_id, phase="calibration",
                                        seq_key=key, attempt=1, first_sample_index=first,
                                        packets=packets, imu=IMU, **arrays)
            return write

        cpu0 = db.submit(lambda conn: time.thread_time()).result()
        futures = [db.submit(job(*c)) for c in chunks]
        for f in futures:
            f.result()
        cpu = db.submit(lambda conn: time.thread_time()).result() - cpu0
        db._writer.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    finally:
        db.close()
    return cpu, os.path.getsize(path)


def main() -> None:
    profile = load_profile()
    t0 = time.monotonic()
    rec, _ = simulate_run(ScenarioConfig(grade="navigation", seed=1, sample_rate_hz=RATE))
    chunks = _chunks(rec)
    samples = sum(len(c[2]["t"]) for c in chunks)
    seconds = samples / RATE
    print(f"default profile ({profile.name}, {len(rec.sequences)} sequences) at {RATE:g} Hz "
          f"KVH: {samples:,} samples, {len(chunks)} chunks (simulated in "
          f"{time.monotonic() - t0:.0f} s)")
    with tempfile.TemporaryDirectory() as d:
        figures = {}
        for name, first in (("first format (baseline)", True), ("today", False)):
            cpu, size = _store(Path(d) / f"{first}.db", chunks, first)
            figures[name] = (cpu, size)
            print(f"  {name:24s} {size / samples:6.1f} bytes/sample ({size / 1e6:6.1f} MB); "
                  f"writer CPU {cpu / seconds * SLOTS * 100:5.2f} % of a core "
                  f"for {SLOTS} slots at {RATE:g} Hz")
        cpu = figures["today"][0]
        print(f"  today at a simulator's speed 50, one slot at {RATE:g} Hz (50,000 samples/s): "
              f"writer CPU {cpu / seconds * 50 * 100:.1f} % of a core")
        base, now = figures["first format (baseline)"][1], figures["today"][1]
        print(f"  today / first format: {now / base:.3f} of the bytes "
              f"(target <= 40 bytes/sample, <= 10 % of a core)")
    pushed = []
    for s in rec.sequences:
        clock0 = round(float(s.t[0]) * RATE) - 1
        _, a = imu_packets(IMU, s.dtheta, s.dv, clock0)
        pushed.append(replace(s, t=a["t"], dtheta=a["dtheta"], dv=a["dv"]))
    body = recording_to_bytes(replace(rec, sequences=tuple(pushed)))
    kept = len(pack_recording(body)[1])
    runs_per_year = SLOTS * UNITS_PER_HOUR * 16 * 250
    print(f"  recording file (download, export, fleet push): {len(body) / samples:.1f} "
          f"bytes/sample, {len(body) / 1e6:.1f} MB per run")
    print(f"  the fleet keeps it compressed: {kept / samples:.1f} bytes/sample, "
          f"{kept / 1e6:.1f} MB per run (as pushed: {len(body) / 1e6:.1f} MB); a line of "
          f"{SLOTS} slots ({runs_per_year:,.0f} runs a year): {kept * runs_per_year / 1e12:.2f} "
          f"TB a year (as pushed: {len(body) * runs_per_year / 1e12:.2f} TB)")

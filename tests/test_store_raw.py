"""Raw chunks stored once: packets compressed, arrays derived on read by the reader's
decoding; arrays-only chunks and chunks of the first format stay readable."""

from __future__ import annotations

import numpy as np
import pytest

from station.imu.settings import ImuSettings
from station.store import raw as raw_store
from station.store.db import Database
from tests.stored_runs import add_first_format_chunk, imu_packets
from tests.test_store_runs import new_run

KVH = ImuSettings(port="stored", sample_rate_hz=1000.0)
STIM = ImuSettings(port="stored", codec="stim300", sample_rate_hz=500, gyro_output="rate",
                   accel_output="rate", termination="crlf")


def _increments(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    dtheta = 1e-5 + 1e-6 * rng.standard_normal((n, 3))
    dv = np.array([0.0, 0.0, 9.8e-3]) + 1e-5 * rng.standard_normal((n, 3))
    return dtheta, dv


def _add(conn, rid: int, first: int, packets: bytes | None, arrays: dict, imu=None,
         **kw) -> None:
    raw_store.add_chunk(conn, run_id=rid, phase="calibration", seq_key="s0", attempt=1,
                        first_sample_index=first, packets=packets, imu=imu, **arrays, **kw)


@pytest.mark.parametrize("imu", [KVH, STIM], ids=["kvh1750", "stim300"])
def test_packets_are_stored_once_and_read_back_as_the_reader_decoded_them(
        db: Database, imu: ImuSettings) -> None:
    rid = new_run(db)
    packets, arrays = imu_packets(imu, *_increments(2500), 7_000)
    size = imu.make_codec().packet_size
    for a, b in ((1000, 2500), (0, 1000)):  # written out of order, one transaction each
        with db.write() as conn:
            _add(conn, rid, 7_000 + a, packets[a * size:b * size],
                 {k: v[a:b] for k, v in arrays.items()}, imu, crc_errors=int(a == 1000))
    rows = db.query("SELECT codec, arrays, length(packets) AS size, decoding FROM raw_chunks")
    assert {r["codec"] for r in rows} == {"zstd-packets"}
    assert all(r["arrays"] is None for r in rows)
    assert sum(r["size"] for r in rows) < 0.8 * len(packets)  # compressed
    got = raw_store.read_sequence(db, rid, "calibration", "s0", 1)
    assert np.array_equal(got.index, 7_000 + np.arange(2500))
    for k in ("t", "dtheta", "dv", "counter", "status"):
        assert np.array_equal(getattr(got, k), arrays[k]), k
        assert getattr(got, k).dtype == arrays[k].dtype, k
    assert got.crc_errors == 1


def test_packets_that_do_not_decode_to_the_readers_arrays_are_refused(db: Database) -> None:
    rid = new_run(db)
    packets, arrays = imu_packets(KVH, *_increments(100), 0)
    wrong = {**arrays, "dv": arrays["dv"] * 1.5}
    with pytest.raises(raw_store.RawDataError, match="decode to other dv values"), \
            db.write() as conn:
        _add(conn, rid, 0, packets, wrong, KVH)
    with pytest.raises(ValueError, match="with the IMU settings"), db.write() as conn:
        _add(conn, rid, 0, packets, arrays)
    assert raw_store.chunk_count(db, rid) == 0


def test_arrays_only_and_first_format_chunks_stay_readable(db: Database) -> None:
    rid = new_run(db)
    packets, arrays = imu_packets(KVH, *_increments(300), 0)
    with db.write() as conn:
        _add(conn, rid, 0, None, {k: v[:100] for k, v in arrays.items()})
        add_first_format_chunk(conn, run_id=rid, seq_key="s0", attempt=1,
                               first_sample_index=100,
                               arrays={k: v[100:300] for k, v in arrays.items()},
                               packets=packets[100 * 36:])
    assert [r[0] for r in db.query("SELECT codec FROM raw_chunks ORDER BY id")] == ["npz", "npz"]
    got = raw_store.read_sequence(db, rid, "calibration", "s0", 1)
    assert np.array_equal(got.dtheta, arrays["dtheta"]) and np.array_equal(got.t, arrays["t"])


def test_a_damaged_or_unknown_chunk_says_which(db: Database) -> None:
    rid = new_run(db)
    packets, arrays = imu_packets(KVH, *_increments(50), 0)
    with db.write() as conn:
        _add(conn, rid, 0, packets, arrays, KVH)
        conn.execute("UPDATE raw_chunks SET packets = substr(packets, 1, 20)")
    with pytest.raises(raw_store.RawDataError, match=r"not readable \(the one from sample 0"):
        raw_store.read_sequence(db, rid, "calibration", "s0", 1)
    with db.write() as conn:
        conn.execute("UPDATE raw_chunks SET codec = 'lz9-future'")
    with pytest.raises(raw_store.RawDataError, match=r"'lz9-future'.*not known"):
        raw_store.read_sequence(db, rid, "calibration", "s0", 1)

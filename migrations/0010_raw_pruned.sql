-- 0010: where the raw data of a run went when `srt-station db prune` removed them from
-- the station (station/store/prune.py). One row per pruned run: when, the SHA-256 and
-- size of its recording (as recording_digests has it), the fleet that confirmed holding
-- that very recording (NULL when pruned with --force without a confirmed copy) and the
-- digest it answered. The run's record, coefficient sets, verdicts, events and its
-- certificate stay; only its raw_chunks rows are gone.
CREATE TABLE raw_pruned (
    run_id          INTEGER PRIMARY KEY REFERENCES runs (id),
    pruned_at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    sha256          TEXT,
    size_bytes      INTEGER,
    fleet_url       TEXT,
    fleet_sha256    TEXT,
    forced          INTEGER NOT NULL DEFAULT 0 CHECK (forced IN (0, 1))
);

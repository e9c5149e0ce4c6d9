-- 0006: the SHA-256 of each run's recording as the station serves it (the .npz bytes of
-- the run page's download and GET /api/v1/runs/{id}/recording), for the calibration
-- certificate. Written the first time the file is made after the run has ended (a
-- download or the certificate), then kept: the certificate names the file as it was
-- first served, even if later software compresses the same data to other bytes.
-- One row per run; never deleted by cascade (it records what was delivered).
CREATE TABLE recording_digests (
    run_id            INTEGER PRIMARY KEY REFERENCES runs (id),
    sha256            TEXT NOT NULL CHECK (length(sha256) = 64),
    size_bytes        INTEGER NOT NULL CHECK (size_bytes > 0),
    software_version  TEXT NOT NULL,
    created_at        TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

-- The trend page's latest solved set of each unit (station/store/trends.py) as a scan of
-- this index alone, instead of 10,000 table lookups for a station's history.
CREATE INDEX coefficient_sets_kind_unit ON coefficient_sets (kind, unit_id, id);

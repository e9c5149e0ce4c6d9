-- 0001: the whole station schema. Released: never edit; add 0002_... files instead.
--
-- Conventions
--   * timestamps (*_at, ts): ISO-8601 UTC text, milliseconds, 'Z' suffix
--     ('2026-12-13T19:03:15.123Z'), the form of strftime('%Y-%m-%dT%H:%M:%fZ','now') and
--     of station.store.db.utcnow(); they sort as text.
--   * durations and IMU-clock times: REAL seconds (duration_s, start_t0 ...).
--   * JSON columns: TEXT checked by json_valid().
--   * rows that record measurements are never deleted by cascade: foreign keys restrict.

CREATE TABLE stations (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    site        TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(site)),  -- Site as JSON
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

CREATE TABLE units (
    id          INTEGER PRIMARY KEY,
    serial      TEXT NOT NULL UNIQUE,
    model       TEXT,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

-- A product profile's limits (and the whole profile body) as it was when a run used it.
CREATE TABLE limits_versions (
    id            INTEGER PRIMARY KEY,
    profile_name  TEXT NOT NULL,
    version       INTEGER NOT NULL,
    body          TEXT NOT NULL,              -- profile/limits as JSON (or TOML text)
    body_format   TEXT NOT NULL DEFAULT 'json' CHECK (body_format IN ('json', 'toml')),
    sha256        TEXT,
    created_by    TEXT,
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    UNIQUE (profile_name, version)
);

CREATE TABLE runs (
    id                 INTEGER PRIMARY KEY,
    unit_id            INTEGER NOT NULL REFERENCES units (id),
    station_id         INTEGER REFERENCES stations (id),
    operator           TEXT NOT NULL,
    profile_name       TEXT NOT NULL,
    profile_version    INTEGER,
    profile            TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(profile)),  -- as run
    site               TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(site)),
    sample_rate_hz     REAL,
    status             TEXT NOT NULL DEFAULT 'running'
                       CHECK (status IN ('running', 'interrupted', 'finished', 'aborted')),
    outcome            TEXT CHECK (outcome IN ('PASS', 'FAIL', 'ABORTED')),
    reasons            TEXT NOT NULL DEFAULT '[]' CHECK (json_valid(reasons)),
    aborted_by         TEXT,                  -- who or what stopped it: user, 'estop', ...
    started_at         TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    ended_at           TEXT,
    duration_s         REAL,                  -- station time (IMU clock), simulated or real
    software_version   TEXT NOT NULL,
    config_hash        TEXT NOT NULL,
    limits_version_id  INTEGER REFERENCES limits_versions (id),
    coefficients_in    TEXT CHECK (coefficients_in IS NULL OR json_valid(coefficients_in)),
    result             TEXT CHECK (result IS NULL OR json_valid(result)),  -- processing JSON
    sim_truth          TEXT CHECK (sim_truth IS NULL OR json_valid(sim_truth)),
    resumed_count      INTEGER NOT NULL DEFAULT 0,
    sequences_reused   INTEGER NOT NULL DEFAULT 0,
    CHECK ((status IN ('finished', 'aborted')) = (outcome IS NOT NULL))
);
CREATE INDEX runs_started ON runs (started_at DESC, id DESC);
CREATE INDEX runs_unit ON runs (unit_id, started_at DESC);
CREATE INDEX runs_outcome ON runs (outcome, started_at DESC);
CREATE INDEX runs_status ON runs (status);

-- One attempt at one sequence of a run. phase: the calibration pass or the verification
-- pass run with the new coefficients applied.
CREATE TABLE sequence_results (
    id              INTEGER PRIMARY KEY,
    run_id          INTEGER NOT NULL REFERENCES runs (id),
    phase           TEXT NOT NULL DEFAULT 'calibration'
                    CHECK (phase IN ('calibration', 'verification')),
    seq_key         TEXT NOT NULL,            -- unique in the run: 's0', 's1', ...
    seq_id          TEXT NOT NULL,            -- Table 1 id or a user-defined name
    position        INTEGER NOT NULL,         -- order in the run's schedule
    attempt         INTEGER NOT NULL,         -- 1, 2, ...
    status          TEXT NOT NULL CHECK (status IN ('running', 'ok', 'failed')),
    spec            TEXT NOT NULL CHECK (json_valid(spec)),  -- inner/outer, rotations, rate
    start_t0        REAL,                     -- windows on the IMU clock, seconds
    start_t1        REAL,
    end_t0          REAL,
    end_t1          REAL,
    measurements    TEXT CHECK (measurements IS NULL OR json_valid(measurements)),
    quality         TEXT CHECK (quality IS NULL OR json_valid(quality)),
    failure_reason  TEXT,
    started_at      TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    ended_at        TEXT,
    UNIQUE (run_id, phase, seq_key, attempt)
);
CREATE INDEX sequence_results_run ON sequence_results (run_id, phase, position, attempt);

-- Raw IMU data as received, about one second per row, written as they arrive.
-- arrays: codec 'npz' = numpy .npz (compressed) of t (N,), dtheta (N,3), dv (N,3),
-- counter (N,), status (N,); packets: the raw serial bytes of those samples, if kept.
CREATE TABLE raw_chunks (
    id                  INTEGER PRIMARY KEY,
    run_id              INTEGER NOT NULL REFERENCES runs (id),
    phase               TEXT NOT NULL DEFAULT 'calibration'
                        CHECK (phase IN ('calibration', 'verification')),
    seq_key             TEXT NOT NULL,
    attempt             INTEGER NOT NULL,
    first_sample_index  INTEGER NOT NULL,
    n                   INTEGER NOT NULL CHECK (n > 0),
    codec               TEXT NOT NULL,
    arrays              BLOB,
    packets             BLOB,
    missing             INTEGER NOT NULL DEFAULT 0,  -- counter gaps inside the chunk
    crc_errors          INTEGER NOT NULL DEFAULT 0,
    created_at          TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    CHECK (arrays IS NOT NULL OR packets IS NOT NULL)
);
CREATE INDEX raw_chunks_seq ON raw_chunks (run_id, phase, seq_key, attempt, first_sample_index);

-- Everything that happened: state changes, fixture commands/status, IMU health, faults.
CREATE TABLE events (
    id            INTEGER PRIMARY KEY,
    run_id        INTEGER REFERENCES runs (id),   -- NULL: station-level event
    ts            TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    sample_index  INTEGER,                        -- IMU sample index when it happened
    kind          TEXT NOT NULL,                  -- 'state', 'fixture', 'imu', 'fault', ...
    level         TEXT NOT NULL DEFAULT 'info'
                  CHECK (level IN ('debug', 'info', 'warning', 'error')),
    message       TEXT NOT NULL,
    data          TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(data))
);
CREATE INDEX events_run ON events (run_id, id);

-- Coefficients (the compensation, CoefficientSet.as_dict()) and the solved errors.
-- kind: 'solved' from a calibration run, 'verification' residual errors after applying,
-- 'nominal' the starting point of a new unit.
CREATE TABLE coefficient_sets (
    id           INTEGER PRIMARY KEY,
    unit_id      INTEGER NOT NULL REFERENCES units (id),
    run_id       INTEGER REFERENCES runs (id),
    kind         TEXT NOT NULL CHECK (kind IN ('solved', 'verification', 'nominal')),
    "values"     TEXT NOT NULL CHECK (json_valid("values")),  -- coefficients
    errors       TEXT CHECK (errors IS NULL OR json_valid(errors)),  -- 24 errors, SI
    sigma        TEXT CHECK (sigma IS NULL OR json_valid(sigma)),
    passed       INTEGER,                        -- 1/0 against the run's limits, NULL n/a
    created_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    approved_by  TEXT,
    approved_at  TEXT
);
CREATE INDEX coefficient_sets_unit ON coefficient_sets (unit_id, created_at DESC);
CREATE INDEX coefficient_sets_run ON coefficient_sets (run_id);

CREATE TABLE users (
    id             INTEGER PRIMARY KEY,
    username       TEXT NOT NULL UNIQUE,
    password_hash  TEXT NOT NULL,
    role           TEXT NOT NULL CHECK (role IN ('operator', 'engineer', 'admin')),
    disabled       INTEGER NOT NULL DEFAULT 0 CHECK (disabled IN (0, 1)),
    created_at     TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    last_login_at  TEXT
);

CREATE TABLE sessions (
    id          INTEGER PRIMARY KEY,
    token_hash  TEXT NOT NULL UNIQUE,
    user_id     INTEGER NOT NULL REFERENCES users (id) ON DELETE CASCADE,
    csrf_token  TEXT NOT NULL,
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    expires_at  TEXT NOT NULL
);
CREATE INDEX sessions_user ON sessions (user_id);
CREATE INDEX sessions_expires ON sessions (expires_at);

CREATE TABLE api_tokens (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL,
    token_hash    TEXT NOT NULL UNIQUE,
    scope         TEXT NOT NULL,
    created_by    TEXT,
    created_at    TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    revoked_at    TEXT,
    last_used_at  TEXT,
    use_count     INTEGER NOT NULL DEFAULT 0
);

CREATE TABLE audit_log (
    id        INTEGER PRIMARY KEY,
    ts        TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    username  TEXT,                    -- NULL: the station itself / a machine
    action    TEXT NOT NULL,           -- 'run.start', 'run.abort', 'limits.change', ...
    target    TEXT,                    -- 'run:12', 'user:alice', ...
    detail    TEXT NOT NULL DEFAULT '{}' CHECK (json_valid(detail)),
    ip        TEXT
);
CREATE INDEX audit_log_ts ON audit_log (ts DESC, id DESC);

-- Results to push to the MES; written in the transaction that finishes the run.
CREATE TABLE outbox (
    id               INTEGER PRIMARY KEY,
    run_id           INTEGER REFERENCES runs (id),
    payload          TEXT NOT NULL CHECK (json_valid(payload)),
    idempotency_key  TEXT NOT NULL UNIQUE,
    status           TEXT NOT NULL DEFAULT 'pending'
                     CHECK (status IN ('pending', 'delivered', 'failed')),
    attempts         INTEGER NOT NULL DEFAULT 0,
    next_attempt_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    last_error       TEXT,
    created_at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    delivered_at     TEXT
);
CREATE INDEX outbox_due ON outbox (status, next_attempt_at);

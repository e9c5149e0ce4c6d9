-- 0001: the fleet schema (PostgreSQL). Released: never edit; add 0002_... files instead.
--
-- A run is stored as its station pushed it: the full record (the station's
-- GET /api/v1/runs/{id} document, kept as sent in `record`), the profile body it ran with
-- and its recording (the .npz bytes, served back verbatim). Columns beside the record are
-- copies of its fields for listing, filtering and trends; they never disagree with it
-- because ingest (fleet/ingest.py) writes both in one transaction and nothing updates
-- either afterwards.
--
-- Conventions: timestamps timestamptz (UTC); the run key is (station, the station's own
-- run id); a station is the NAME of the push token that pushed its runs.

CREATE TABLE stations (
    id            integer GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name          text NOT NULL UNIQUE,
    created_at    timestamptz NOT NULL DEFAULT now(),
    last_push_at  timestamptz
);

-- push: a station (its NAME is the station); read: the MES and other API clients.
CREATE TABLE tokens (
    id            integer GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name          text NOT NULL CHECK (name <> ''),
    scope         text NOT NULL CHECK (scope IN ('push', 'read')),
    token_hash    text NOT NULL UNIQUE,             -- sha256 hex of the secret
    created_by    text,
    created_at    timestamptz NOT NULL DEFAULT now(),
    revoked_at    timestamptz,
    last_used_at  timestamptz                       -- updated at most once a minute
);

CREATE TABLE units (
    id          bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    serial      text NOT NULL UNIQUE,
    model       text,                               -- as the newest run said
    created_at  timestamptz NOT NULL DEFAULT now()
);

-- Product profile bodies as runs used them, stored once (most runs share a few).
CREATE TABLE profiles (
    sha256  text PRIMARY KEY,
    name    text NOT NULL,
    body    jsonb NOT NULL
);

CREATE TABLE runs (
    id                bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    station_id        integer NOT NULL REFERENCES stations (id),
    station_run_id    bigint NOT NULL,              -- the run's id in the station's database
    unit_id           bigint NOT NULL REFERENCES units (id),
    model             text,
    status            text NOT NULL CHECK (status IN ('finished', 'aborted')),
    outcome           text NOT NULL CHECK (outcome IN ('PASS', 'FAIL', 'ABORTED')),
    operator          text NOT NULL,
    started_at        timestamptz NOT NULL,
    ended_at          timestamptz,
    profile_name      text NOT NULL,
    profile_version   integer,
    profile_sha256    text REFERENCES profiles (sha256),
    software_version  text NOT NULL,
    record_version    integer NOT NULL,
    passed            boolean,                      -- the station's coefficient set passed
    record            json NOT NULL,                -- exactly as pushed (text kept)
    record_sha256     text NOT NULL,                -- of the record text as first pushed
    recording_sha256  text,                         -- NULL: the run has no recording
    idempotency_key   text,
    received_at       timestamptz NOT NULL DEFAULT now(),
    UNIQUE (station_id, station_run_id)
);
ALTER TABLE runs ALTER COLUMN record SET COMPRESSION lz4;
-- Keyset pages (started_at, id) newest first: all runs, one unit, one station, an outcome.
CREATE INDEX runs_started ON runs (started_at DESC, id DESC);
CREATE INDEX runs_unit ON runs (unit_id, started_at DESC, id DESC);
CREATE INDEX runs_station ON runs (station_id, started_at DESC, id DESC);
CREATE INDEX runs_outcome ON runs (outcome, started_at DESC, id DESC);

-- The recording of a run, the bytes the station sent (already deflated inside the .npz,
-- so TOAST compression would only cost CPU: EXTERNAL stores them out of line as they are).
CREATE TABLE recordings (
    run_id  bigint PRIMARY KEY REFERENCES runs (id),
    sha256  text NOT NULL,
    size    bigint NOT NULL CHECK (size > 0),
    data    bytea NOT NULL
);
ALTER TABLE recordings ALTER COLUMN data SET STORAGE EXTERNAL;

-- One row per estimated parameter of a run's coefficient set: a unit's series, the points
-- of a trend. set_id 0 is the station's own set (in the record); a re-processed set has
-- its coefficient_sets id.
CREATE TABLE run_parameters (
    run_id      bigint NOT NULL REFERENCES runs (id),
    set_id      bigint NOT NULL DEFAULT 0,
    param       text NOT NULL,
    started_at  timestamptz NOT NULL,
    station_id  integer NOT NULL,
    unit_id     bigint NOT NULL,
    model       text,
    value       double precision,
    sigma       double precision,
    verdict     text,
    PRIMARY KEY (run_id, set_id, param)
);
CREATE INDEX run_parameters_points ON run_parameters (param, set_id, started_at);

-- Trends across the fleet read sums per (parameter, day, station, model), kept by ingest
-- and re-processing in the transaction that stores the run's parameters: a trend costs
-- days x stations x models, however many runs there are. source 0: the stations' own
-- sets; otherwise the re-processing batch. Days are UTC; every trend bucket (day, week
-- from Monday, month) is a whole number of days, so bucketed sums are exact.
CREATE TABLE trend_daily (
    param       text NOT NULL,
    source      bigint NOT NULL,
    day         date NOT NULL,
    station_id  integer NOT NULL,
    model       text NOT NULL,                      -- '' when the run named none
    n           integer NOT NULL,                   -- values
    sum         double precision NOT NULL,
    sumsq       double precision NOT NULL,
    min         double precision NOT NULL,
    max         double precision NOT NULL,
    n_sigma     integer NOT NULL,                   -- values that had a sigma
    sum_sigma   double precision NOT NULL,
    -- The sums ride in the key's index: a trend is an index-only scan of one parameter's
    -- entries, not a visit to heap pages that the other parameters' rows share.
    PRIMARY KEY (param, source, day, station_id, model)
        INCLUDE (n, sum, sumsq, min, max, n_sigma, sum_sigma)
);

-- Re-processing: a batch (what the engineer asked for) and one job per run. Workers claim
-- jobs with FOR UPDATE SKIP LOCKED and hold them by a lease that they renew while they
-- work; a job whose lease ran out (its worker died) is claimed again, up to max_attempts.
CREATE TABLE reprocess_batches (
    id              bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    model           text,
    since           timestamptz,
    profile_sha256  text REFERENCES profiles (sha256),  -- NULL: each run's own profile
    created_by      text,
    created_at      timestamptz NOT NULL DEFAULT now(),
    total           integer NOT NULL
);

CREATE TABLE reprocess_jobs (
    id            bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    batch_id      bigint NOT NULL REFERENCES reprocess_batches (id),
    run_id        bigint NOT NULL REFERENCES runs (id),
    state         text NOT NULL DEFAULT 'queued'
                  CHECK (state IN ('queued', 'running', 'done', 'failed')),
    attempts      integer NOT NULL DEFAULT 0,
    max_attempts  integer NOT NULL DEFAULT 3 CHECK (max_attempts >= 1),
    worker        text,
    lease_until   timestamptz,
    started_at    timestamptz,
    finished_at   timestamptz,
    error         text,
    UNIQUE (batch_id, run_id)
);
-- Claims look only at jobs still to do, however many are done.
CREATE INDEX reprocess_jobs_open ON reprocess_jobs (id) WHERE state IN ('queued', 'running');
CREATE INDEX reprocess_jobs_batch ON reprocess_jobs (batch_id, state);

-- A re-processed result, beside the station's original (which stays in runs.record).
CREATE TABLE coefficient_sets (
    id                bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    run_id            bigint NOT NULL REFERENCES runs (id),
    job_id            bigint NOT NULL UNIQUE REFERENCES reprocess_jobs (id),
    "values"          jsonb NOT NULL,               -- CoefficientSet.as_dict()
    errors            jsonb NOT NULL,
    sigma             jsonb NOT NULL,
    verdicts          jsonb NOT NULL,               -- station.verdict.VerdictTable.as_dict()
    passed            boolean,
    result            jsonb NOT NULL,               -- iterations, residual, chi-square, ...
    software_version  text NOT NULL,
    created_at        timestamptz NOT NULL DEFAULT now()
);
CREATE INDEX coefficient_sets_run ON coefficient_sets (run_id);

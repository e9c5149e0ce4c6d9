-- 0007: several units per fixture run (issue 13). A fixture run is one motion program
-- (homing, the planned schedule, the turns) carrying the units in the fixture's slots;
-- each unit keeps its own run row with everything a run has (raw data, sequence
-- attempts, coefficients, verdict, outbox), linked here with the slot it sat in.
-- A one-slot station makes fixture runs of one unit. Runs older than this migration,
-- and runs made outside the runner, have no fixture run (NULL).
CREATE TABLE fixture_runs (
    id          INTEGER PRIMARY KEY,
    station_id  INTEGER NOT NULL REFERENCES stations (id),
    slots       INTEGER NOT NULL CHECK (slots >= 1),
    started_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

ALTER TABLE runs ADD COLUMN fixture_run_id INTEGER REFERENCES fixture_runs (id);
ALTER TABLE runs ADD COLUMN slot INTEGER CHECK (slot IS NULL OR slot >= 1);

CREATE INDEX runs_fixture_run ON runs (fixture_run_id) WHERE fixture_run_id IS NOT NULL;

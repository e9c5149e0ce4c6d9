-- 0004: a push's Idempotency-Key names one result of its station: ingest refuses the same
-- key on another run (fleet/ingest.py), and finds it by this index, not by reading every
-- run of the station.
CREATE INDEX runs_idempotency_key ON runs (station_id, idempotency_key)
    WHERE idempotency_key IS NOT NULL;

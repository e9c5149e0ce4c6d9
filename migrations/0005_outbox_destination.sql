-- 0005: an outbox row says where it goes: the MES (as before) or the fleet server.
--
-- Rows written before this migration were all for the MES. A fleet row is queued for every
-- ended run (station.mes.fleet.queue_ended_runs), at most one per run, so queueing again
-- (the next sweep, a back-fill, a second `srt-station push`) adds nothing.
ALTER TABLE outbox ADD COLUMN destination TEXT NOT NULL DEFAULT 'mes'
    CHECK (destination IN ('mes', 'fleet'));
CREATE UNIQUE INDEX outbox_fleet_run ON outbox (run_id) WHERE destination = 'fleet';
CREATE INDEX outbox_destination_due ON outbox (destination, status, next_attempt_at);

"""The fleet tier: one PostgreSQL history for many stations.

Stations keep their embedded SQLite and push each ended run (its full record and its
recording) to the fleet server; engineers and the MES read the merged history there, and
workers on any machine re-process stored runs from a job queue in PostgreSQL.

    db.py        the connection pool and schema check (migrations/fleet, migrate.py)
    tokens.py    push and read tokens (sha256 at rest)
    ingest.py    storing a pushed run once, idempotently
    storage.py   reads with typed results: run summaries, records, unit histories, trends
    jobs.py      the re-processing queue (FOR UPDATE SKIP LOCKED, leases); worker.py runs it
    server.py    the FastAPI app (`srt-station fleet serve`)
"""

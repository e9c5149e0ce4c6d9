-- 0008: each run's noise figures (gyro angle random walk, velocity random walk, bias
-- instabilities per axis; docs/formats.md section 2, `noise`) in a row of their own, so
-- that trends read a few hundred bytes per run instead of the whole processing result.
-- The same figures stay in runs.result with the Allan curves they were read from; this
-- row is written in the transaction that finishes the run. Runs finished before are
-- filled in from their stored results. Never deleted by cascade.
CREATE TABLE noise_figures (
    run_id   INTEGER PRIMARY KEY REFERENCES runs (id),
    unit_id  INTEGER NOT NULL REFERENCES units (id),
    figures  TEXT NOT NULL CHECK (json_valid(figures))  -- `noise` without its `allan` curves
);
CREATE INDEX noise_figures_unit ON noise_figures (unit_id, run_id);

INSERT INTO noise_figures (run_id, unit_id, figures)
SELECT id, unit_id, json_remove(json_extract(result, '$.noise'), '$.allan')
FROM runs
WHERE result IS NOT NULL AND json_type(result, '$.noise') = 'object';

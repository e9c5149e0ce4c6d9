-- 0002: the verdict table of a coefficient set, stored as the runner judged it.
--
-- verdicts: station.verdict.VerdictTable.as_dict() as JSON (versioned: "version": 1), one
-- row per estimated parameter (value, sigma, limits, verdict, reason) and one per run-level
-- check. Every view of a run reads it (docs/formats.md); nothing judges a second time.
-- Sets written before this migration keep NULL here and are shown as "not judged (recorded
-- before verdicts were stored)": SQL cannot re-run the judge, and a second judgement of
-- an old run is exactly what this column exists to prevent.
ALTER TABLE coefficient_sets ADD COLUMN verdicts TEXT
    CHECK (verdicts IS NULL OR json_valid(verdicts));

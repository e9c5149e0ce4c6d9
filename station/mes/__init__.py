"""Results for the MES: run records (records), the coefficient table (coefficient_table),
recording export (recording_export) and store-and-forward delivery of the outbox (push)."""

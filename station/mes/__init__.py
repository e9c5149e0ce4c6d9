"""Results for the MES: run records (records), the coefficient table (coefficient_table)
and store-and-forward delivery of the outbox (push). A run's raw data as a recording come
from the store's one reader (station.store.stored_run)."""

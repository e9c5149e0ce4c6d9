-- 0003: recordings compressed. A recording pushed from now on is kept zstd-compressed
-- (codec 'zstd', fleet/storage.py pack_recording); `size` stays the size of the bytes as
-- pushed, which are what the fleet serves back (decompressed, the same bytes and sha256).
-- Rows stored before keep codec 'identity': the bytes as pushed.
ALTER TABLE recordings ADD COLUMN codec text NOT NULL DEFAULT 'identity'
    CHECK (codec IN ('identity', 'zstd'));

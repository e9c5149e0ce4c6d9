-- 0009: raw data stored once. A chunk of codec 'zstd-packets' holds in `packets` the
-- packets as received (byte planes transposed, zstd) and in `decoding` the IMU settings
-- that decode them (station.imu.settings.ImuSettings.decoding, JSON); `arrays` is NULL.
-- Chunks of codec 'npz' keep their decoded arrays (and, when stored by the first format,
-- the uncompressed packets beside them) until `srt-station db upgrade` converts them
-- run by run (station/store/repack.py), which a SQL file cannot do.
ALTER TABLE raw_chunks ADD COLUMN decoding TEXT
    CHECK (decoding IS NULL OR json_valid(decoding));

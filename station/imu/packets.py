"""Packets as received, decoded again: the reader's own decoding, for stored raw data.

    t, dtheta, dv, counter, status = decode_packets(settings, packets, first_index)

The serial reader (station.imu.reader) decodes each batch of valid packets with the
codec (`decode_batch`), converts the fields to SI increments (`ImuSettings.to_increments`)
and times sample k at `sample_time(k)`. Stored raw data keep only the packets (and the
settings that decode them, `ImuSettings.decoding`); this module runs the same three steps
on them, so the arrays read back are bit for bit the ones the runner saw. The packets of
one stored chunk are contiguous on the sample clock (the recorder splits chunks at gaps),
so sample i has index `first_index + i`.
"""

from __future__ import annotations

import numpy as np

from station.imu.codec import Codec, rows_of
from station.imu.settings import ImuSettings
from station.imu.stream import sample_time


def decode_packets(settings: ImuSettings, packets: bytes, first_index: int,
                   codec: Codec | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """t (n,), dtheta (n, 3), dv (n, 3), counter (n,), status (n,) of n packets; `codec`:
    the one `settings.make_codec()` makes, when the caller keeps it.

    Raises ValueError when `packets` is not a whole number of the codec's packets."""
    codec = codec or settings.make_codec()
    size = codec.packet_size
    if len(packets) == 0 or len(packets) % size:
        raise ValueError(f"{len(packets)} bytes are not whole {settings.codec} packets "
                         f"of {size} bytes")
    batch = codec.decode_batch(rows_of(packets, size))
    dtheta, dv = settings.to_increments(batch.gyro, batch.accel)
    index = first_index + np.arange(len(batch), dtype=np.int64)
    return (sample_time(index, settings.sample_rate_hz), dtheta, dv, batch.counter,
            batch.status)

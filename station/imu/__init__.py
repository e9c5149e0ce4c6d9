"""IMU serial link: codecs (KVH 1750 format A, STIM300 datagram 0x93), device settings,
the asyncio reader, and `ImuStream`, the interface the runner uses (station.imu.stream)."""

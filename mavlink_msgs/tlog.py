"""Telemetry logs in the ``.tlog`` format MAVProxy and pymavlink read (``mavlogdump.py``).

Per packet: an 8-byte big-endian timestamp in microseconds since the Unix epoch, then the raw
MAVLink frame.  (pymavlink's own ``mavlink_connection(path, write=True)`` writes no timestamps,
and a UDP connection's ``setup_logfile()`` writes nothing — peers.md — so we write it ourselves.)
"""
from __future__ import annotations

import struct
import time

_STAMP = struct.Struct(">Q")


class TlogWriter:
    def __init__(self, path, clock=time.time):
        self.f = open(path, "wb", buffering=1 << 16)
        self.clock = clock
        self.packets = 0

    def write(self, raw: bytes, t: float | None = None) -> None:
        t = self.clock() if t is None else t
        self.f.write(_STAMP.pack(int(t * 1e6)) + raw)
        self.packets += 1

    def close(self) -> None:
        self.f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

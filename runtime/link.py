"""The daemon's MAVLink side: connection, signing, source filtering, unit conversion.

Everything MAVLink-specific stops here. Incoming packets are parsed robustly (malformed,
badly signed or unsigned-when-signing packets are counted and dropped), filtered by
source (only the vehicle's autopilot and the configured ground stations are listened
to), validated, and turned into typed readings in SI units: :class:`GpsFix` (degrees),
:class:`CompassReading` (rad), :class:`LidarScan` (metres, contract order). A reading
that fails validation (NaN, out of range, wrong lidar layout) is counted and dropped;
the daemon then sees the sensor as stale, which is what its failsafe acts on.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aquashield.core.mavlink import (
    TlogWriter,
    decode_obstacle_distance,
    encode,
    mavlink,
    open_connection,
    read_datagram,
)


@dataclass(frozen=True)
class GpsFix:
    lat_deg: float
    lon_deg: float


@dataclass(frozen=True)
class CompassReading:
    heading_rad: float


@dataclass(frozen=True)
class LidarScan:
    ranges_m: np.ndarray
    """15 ranges, contract order (port abeam to starboard abeam), clipped to the max range."""


@dataclass
class LinkCounters:
    received: int = 0
    malformed: int = 0
    bad_signature: int = 0
    foreign_source: int = 0
    invalid_reading: int = 0
    sent: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class RuntimeLink:
    def __init__(self, url: str, sysid: int, vehicle_sysid: int, gcs_sysids: tuple[int, ...],
                 signing_key: bytes | None = None, tlog: Path | None = None, lidar_range_m: float = 10.0):
        self.conn, self.datagrams = open_connection(url, sysid, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, signing_key)
        self.sysid = sysid
        self.vehicle_sysid = vehicle_sysid
        self.gcs_sysids = set(gcs_sysids)
        self.lidar_range_m = lidar_range_m
        self.counters = LinkCounters()
        self.tlog = TlogWriter(tlog) if tlog is not None else None
        self.mav = self.conn.mav

    def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()
        self.conn.close()

    @property
    def fd(self):
        return getattr(self.conn, "fd", None)

    def send(self, msg) -> None:
        buf = encode(self.mav, msg)
        self.conn.write(buf)
        self.counters.sent += 1
        if self.tlog is not None:
            self.tlog.write(buf)

    # ------------------------------------------------------------------ input
    def read(self) -> list:
        """Packets that arrived (non-blocking), from accepted sources only."""
        out = []
        for _ in range(1000):
            got = read_datagram(self.conn, self.datagrams)
            if got is None:
                break
            msgs, rejects = got
            for kind in rejects:  # everything but a bad signature is malformed input
                if kind == "signature":
                    self.counters.bad_signature += 1
                else:
                    self.counters.malformed += 1
            for m in msgs:
                if not self.from_vehicle(m) and m.get_srcSystem() not in self.gcs_sysids:
                    self.counters.foreign_source += 1
                    continue
                self.counters.received += 1
                if self.tlog is not None:
                    self.tlog.write(m.get_msgbuf())
                out.append(m)
        return out

    def from_vehicle(self, m) -> bool:
        return m.get_srcSystem() == self.vehicle_sysid and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1

    # ------------------------------------------------------------- conversion
    def _invalid(self) -> None:
        self.counters.invalid_reading += 1

    def gps(self, m) -> GpsFix | None:
        """A 3-D fix from GPS_RAW_INT / GLOBAL_POSITION_INT, or None (no fix or invalid)."""
        if m.get_type() == "GPS_RAW_INT" and m.fix_type < mavlink.GPS_FIX_TYPE_3D_FIX:
            return None
        lat, lon = m.lat * 1e-7, m.lon * 1e-7
        if not (abs(lat) <= 90.0 and abs(lon) <= 180.0) or (m.lat == 0 and m.lon == 0):
            self._invalid()
            return None
        return GpsFix(lat, lon)

    def compass(self, m) -> CompassReading | None:
        """Heading from SCALED_IMU's magnetometer (level boat): atan2(-ymag, xmag)."""
        x, y = float(m.xmag), float(m.ymag)
        if not (math.isfinite(x) and math.isfinite(y)) or math.hypot(x, y) < 1.0:
            self._invalid()
            return None
        return CompassReading(math.atan2(-y, x) % (2 * math.pi))

    def lidar(self, m) -> LidarScan | None:
        """The 15-ray scan from OBSTACLE_DISTANCE in ArduPilot's layout (sectors from -90 deg)."""
        ranges = decode_obstacle_distance(m, self.lidar_range_m)
        if ranges is None:
            self._invalid()
            return None
        return LidarScan(ranges)

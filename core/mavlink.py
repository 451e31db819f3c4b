"""The MAVLink vocabulary both ends share: connection, datagram parsing, signing, the tlog,
and the lidar's OBSTACLE_DISTANCE layout.

The SITL (:mod:`aquashield.sim_fmu.sitl`) and the onboard daemon (:mod:`aquashield.runtime`)
speak MAVLink 2 through pymavlink's ``ardupilotmega`` dialect. Raw MAVLink units are
converted here, once: the lidar's centimetre sectors to metres in contract order
(:func:`encode_obstacle_distance`, :func:`decode_obstacle_distance`), integers carried in
float fields to ints (:func:`whole_number`).
"""

from __future__ import annotations

import math
import os
import struct
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing, before pymavlink is imported

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from aquashield.core.contract import N_RAYS

LIDAR_INCREMENT_DEG = 180.0 / (N_RAYS - 1)
"""Width of one OBSTACLE_DISTANCE sector: the contract's rays span port abeam to starboard abeam."""
LIDAR_OFFSET_DEG = -90.0
"""Angle of the first sector (port abeam) in the body frame, degrees (ArduPilot's ``angle_offset``)."""
LIDAR_SECTORS = 72
"""Length of OBSTACLE_DISTANCE's ``distances`` array; sectors past the scan are UINT16_MAX (unknown)."""
UNKNOWN_CM = 65535


def encode_obstacle_distance(mav, time_usec: int, ranges_m, range_m: float):
    """OBSTACLE_DISTANCE for a scan of ``N_RAYS`` ranges in contract order (port abeam first),
    in ArduPilot's layout: centimetres, ``max_distance + 1`` for "nothing within range"."""
    max_cm = round(range_m * 100)
    cm = [max_cm + 1 if r >= range_m - 1e-6 else round(r * 100) for r in ranges_m]
    return mav.obstacle_distance_encode(time_usec, mavlink.MAV_DISTANCE_SENSOR_LASER,
                                        cm + [UNKNOWN_CM] * (LIDAR_SECTORS - len(cm)), 13, 10, max_cm,
                                        LIDAR_INCREMENT_DEG, LIDAR_OFFSET_DEG, mavlink.MAV_FRAME_BODY_FRD)


def decode_obstacle_distance(m, range_m: float) -> np.ndarray | None:
    """The ``N_RAYS`` ranges in metres, contract order, clipped to ``range_m``, from an
    OBSTACLE_DISTANCE message; None when its layout is not the contract's (sector width,
    offset, frame) or a sector is unknown."""
    inc = m.increment_f if m.increment_f > 0 else float(m.increment)
    if (not math.isfinite(inc) or not math.isfinite(m.angle_offset)
            or abs(inc - LIDAR_INCREMENT_DEG) > 0.01 or abs(m.angle_offset - LIDAR_OFFSET_DEG) > 0.01
            or m.frame not in (mavlink.MAV_FRAME_BODY_FRD, 0) or m.max_distance <= 0):
        return None
    cm = np.asarray(m.distances[:N_RAYS], np.float64)
    if (cm == UNKNOWN_CM).any():  # unknown sectors: the scan is incomplete
        return None
    ranges = np.where(cm > m.max_distance, range_m, cm / 100.0)
    return np.clip(ranges, 0.0, range_m)


def whole_number(value: float, lo: int, hi: int) -> int | None:
    """``value`` as an int when it is finite, integral and in ``[lo, hi]``; otherwise None.

    MAVLink carries integers in float fields (COMMAND_LONG parameters, PARAM_VALUE); a peer
    may put NaN, infinity or a fraction there, which ``int()`` or ``round()`` would raise on
    or silently truncate.
    """
    v = float(value)
    if not math.isfinite(v) or not v.is_integer() or not lo <= v <= hi:
        return None
    return int(v)


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key: a file of 32 raw bytes or 64 hex digits."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"signing key {path} does not exist") from None
    if len(data) == 32:
        return data
    text = data.decode(errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"signing key {path} holds {len(data)} bytes; it must be 32 raw bytes or 64 hex digits "
                         "(e.g. `python -c \"import os; print(os.urandom(32).hex())\" > key.hex`)")
    return key


class TlogWriter:
    """Appends timestamped raw packets to a ``.tlog``; flushed by :meth:`flush`."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb")  # noqa: SIM115 (kept open for the run; closed in close())

    def write(self, buf: bytes, t_wall: float | None = None) -> None:
        usec = int((time.time() if t_wall is None else t_wall) * 1e6)
        self._f.write(struct.pack(">Q", usec) + bytes(buf))

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free now (for tests, benchmarks and the demo)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_connection(url: str, sysid: int, compid: int, signing_key: bytes | None = None):
    """A robust-parsing pymavlink connection on ``url``, signing everything and accepting only
    good signatures when a key is given; returns (connection, whether it carries datagrams)."""
    try:
        conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                          dialect="ardupilotmega", robust_parsing=True)
    except Exception as e:  # pymavlink raises bare Exceptions and OSErrors for bad URLs
        raise ValueError(f"cannot open MAVLink connection {url!r} ({e}); use e.g. udpout:127.0.0.1:14550, "
                         "udpin:0.0.0.0:14550 or tcpin:127.0.0.1:5760") from None
    conn.mav.robust_parsing = True
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
    return conn, url.startswith("udp")


def encode(mav, msg) -> bytes:
    """Packs ``msg`` (signed when signing is on) and advances the sequence, as ``mav.send`` would."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    return buf


def read_datagram(conn, datagrams: bool) -> tuple[list, list[str]] | None:
    """Parses what one ``recv`` returns (one datagram on UDP): the well-formed messages and, per
    rejected input, its kind (``"crc"``, ``"signature"``, ``"unknown_id"``, ``"truncated"``,
    ``"garbage"``). None when nothing arrived. A packet cut at the end of a datagram is discarded
    there, so it cannot corrupt the next datagram."""
    try:
        data = conn.recv(65535) if datagrams else conn.recv()
    except OSError:
        return None
    if not data:
        return None
    mav = conn.mav
    rejects: list[str] = []
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:  # the parser's last line of defence: count it, never crash
        msgs = []
        rejects.append("garbage")
        mav.buf, mav.buf_index = bytearray(), 0
    if datagrams and mav.buf_len() > 0:
        rejects.append("truncated")
        mav.buf, mav.buf_index = bytearray(), 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    good = []
    for m in msgs:
        kind = m.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(m, "reason", ""))
            rejects.append("crc" if "CRC" in reason else "signature" if "signature" in reason else
                           "unknown_id" if "unknown MAVLink message ID" in reason else "garbage")
        elif kind.startswith("UNKNOWN_"):  # a well-formed frame with an id the dialect lacks
            rejects.append("unknown_id")
        else:
            good.append(m)
    return good, rejects



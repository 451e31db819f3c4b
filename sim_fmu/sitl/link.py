"""The SITL's MAVLink link: a pymavlink connection, robust parsing, faults and the tlog.

Datagrams are parsed one at a time: bytes left over at the end of a UDP datagram are a
truncated packet, counted and discarded, so they cannot corrupt the next datagram.
Every malformed input (garbage, wrong CRC, unknown message id, truncated) is counted
in :class:`LinkStats`; nothing raises. Injected faults (loss, delay, jitter) act on
whole packets in both directions, timed in simulated seconds so that lock-step runs
stay reproducible; TIMESYNC, the lock-step clock, is exempt. The ``.tlog`` holds
every packet sent and every valid packet received, each behind its 8-byte big-endian
microsecond UNIX timestamp (the format MAVProxy writes and ``mavlogdump.py`` reads).
"""

from __future__ import annotations

import heapq
import math
import os
import select
import struct
import time
from dataclasses import asdict, dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing, before pymavlink is imported

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_fmu.scenario import Faults


@dataclass
class LinkStats:
    rx_packets: int = 0
    tx_packets: int = 0
    bad_crc: int = 0
    bad_signature: int = 0
    bad_data: int = 0
    unknown_id: int = 0
    truncated: int = 0
    wrong_target: int = 0
    unauthorised: int = 0
    unsupported: int = 0
    lost_rx: int = 0
    lost_tx: int = 0

    @property
    def rejected(self) -> int:
        return (self.bad_crc + self.bad_signature + self.bad_data + self.unknown_id + self.truncated
                + self.wrong_target + self.unauthorised)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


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


_REJECT_FIELD = {"crc": "bad_crc", "signature": "bad_signature", "unknown_id": "unknown_id",
                 "truncated": "truncated", "garbage": "bad_data"}
"""The :class:`LinkStats` counter of each kind of input :func:`read_datagram` rejects."""


class Link:
    """A MAVLink endpoint on a pymavlink connection URL (``udpout:``, ``udpin:``, ``tcpin:`` ...)."""

    def __init__(self, url: str, sysid: int, compid: int, faults: Faults, seed: int,
                 tlog: Path | None = None, signing_key: bytes | None = None):
        self.conn, self.datagrams = open_connection(url, sysid, compid, signing_key)
        self.faults = faults
        self.rng = np.random.default_rng([seed, 0x4D41])
        self.stats = LinkStats()
        self.tlog = TlogWriter(tlog) if tlog is not None else None
        self._out: list[tuple[float, int, bytes]] = []
        self._in: list[tuple[float, int, object]] = []
        self._n = 0

    def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()
        self.conn.close()

    # ------------------------------------------------------------------ sending
    def _latency(self) -> float:
        f = self.faults
        return f.delay_s + (self.rng.uniform(0.0, f.jitter_s) if f.jitter_s > 0 else 0.0)

    def send(self, msg, now_s: float, exempt: bool = False) -> None:
        """Encodes and sends (or queues, under delay faults) one message at simulated time ``now_s``;
        ``exempt`` messages (the lock-step clock) bypass the injected faults."""
        buf = encode(self.conn.mav, msg)
        if exempt:
            self._write(buf)
            return
        if self.faults.packet_loss and self.rng.random() < self.faults.packet_loss:
            self.stats.lost_tx += 1
            return
        latency = self._latency()
        if latency > 0:
            self._n += 1
            heapq.heappush(self._out, (now_s + latency, self._n, bytes(buf)))
        else:
            self._write(buf)

    def _write(self, buf: bytes) -> None:
        self.conn.write(buf)
        self.stats.tx_packets += 1
        if self.tlog is not None:
            self.tlog.write(buf)

    def release(self, now_s: float) -> None:
        """Sends the delayed packets that are due."""
        while self._out and self._out[0][0] <= now_s:
            self._write(heapq.heappop(self._out)[2])

    # ---------------------------------------------------------------- receiving
    def _read_once(self) -> list:
        got = read_datagram(self.conn, self.datagrams)
        if got is None:
            return []
        msgs, rejects = got
        for kind in rejects:
            field = _REJECT_FIELD[kind]
            setattr(self.stats, field, getattr(self.stats, field) + 1)
        for m in msgs:
            self.stats.rx_packets += 1
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
        return msgs

    def poll(self, now_s: float, timeout_s: float = 0.0) -> list:
        """Messages that have arrived (and are due, under delay faults) by simulated time ``now_s``;
        waits up to ``timeout_s`` wall seconds for the first datagram."""
        fd = getattr(self.conn, "fd", None)
        if timeout_s > 0 and fd is not None:
            try:
                select.select([fd], [], [], timeout_s)
            except (OSError, ValueError):
                time.sleep(timeout_s)
        for _ in range(1000):  # drain, bounded
            got = self._read_once()
            if not got:
                break
            for m in got:
                if m.get_type() == "TIMESYNC":  # the lock-step clock is exempt from injected faults
                    self._n += 1
                    heapq.heappush(self._in, (now_s, self._n, m))
                    continue
                if self.faults.packet_loss and self.rng.random() < self.faults.packet_loss:
                    self.stats.lost_rx += 1
                    continue
                self._n += 1
                heapq.heappush(self._in, (now_s + self._latency(), self._n, m))
        out = []
        while self._in and self._in[0][0] <= now_s:
            out.append(heapq.heappop(self._in)[2])
        return out

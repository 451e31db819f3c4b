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


class Link:
    """A MAVLink endpoint on a pymavlink connection URL (``udpout:``, ``udpin:``, ``tcpin:`` ...)."""

    def __init__(self, url: str, sysid: int, compid: int, faults: Faults, seed: int,
                 tlog: Path | None = None, signing_key: bytes | None = None):
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                                   dialect="ardupilotmega", robust_parsing=True)
        except Exception as e:  # pymavlink raises bare Exceptions and OSErrors for bad URLs
            raise ValueError(f"cannot open MAVLink connection {url!r} ({e}); use e.g. udpout:127.0.0.1:14550, "
                             "udpin:0.0.0.0:14550 or tcpin:127.0.0.1:5760") from None
        self.conn.mav.robust_parsing = True
        if signing_key is not None:  # MAVLink 2 signing: sign everything, accept only good signatures
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=lambda *_: False)
        self.datagrams = url.startswith(("udp", "udpin", "udpout", "udpbcast"))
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
        buf = msg.pack(self.conn.mav)
        self.conn.mav.seq = (self.conn.mav.seq + 1) % 256
        self.conn.mav.total_packets_sent += 1
        self.conn.mav.total_bytes_sent += len(buf)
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
    def _classify_bad(self, m) -> None:
        reason = str(getattr(m, "reason", ""))
        if "CRC" in reason:
            self.stats.bad_crc += 1
        elif "signature" in reason:
            self.stats.bad_signature += 1
        elif "unknown MAVLink message ID" in reason:
            self.stats.unknown_id += 1
        else:
            self.stats.bad_data += 1

    def _read_once(self) -> list:
        try:
            data = self.conn.recv(65535) if self.datagrams else self.conn.recv()
        except OSError:
            return []
        if not data:
            return []
        mav = self.conn.mav
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # the parser's last line of defence: count it, never crash
            msgs = []
            self.stats.bad_data += 1
            mav.buf, mav.buf_index = bytearray(), 0
        if self.datagrams and mav.buf_len() > 0:
            self.stats.truncated += 1
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        good = []
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self._classify_bad(m)
                continue
            if kind.startswith("UNKNOWN_"):  # a well-formed frame with an id the dialect lacks
                self.stats.unknown_id += 1
                continue
            self.stats.rx_packets += 1
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            good.append(m)
        return good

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

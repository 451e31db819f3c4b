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
import select
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aquashield.core.mavlink import TlogWriter, encode, open_connection, read_datagram
from aquashield.sim_fmu.scenario import Faults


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

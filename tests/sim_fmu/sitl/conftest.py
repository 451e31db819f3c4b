"""A SITL in a background thread on a real loopback UDP port, and a pymavlink client for it."""

from __future__ import annotations

import os
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from aquashield.core.mavlink import free_udp_port
from aquashield.sim_fmu.sitl.server import Sitl, SitlConfig

GCS_SYSID = 255


class Client:
    """A ground station on ``udpin``; answers lock-step TIMESYNC requests when asked to."""

    def __init__(self, port: int, sysid: int = GCS_SYSID, lockstep: bool = False):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid,
                                               source_component=190, dialect="ardupilotmega")
        self.lockstep = lockstep
        self.frames = 0
        self.pending = None
        self.log: list = []

    @property
    def mav(self):
        return self.conn.mav

    def recv(self, timeout: float = 5.0, advance: bool = True):
        """Next message, or None at the time-out. In lock-step, a frame's TIMESYNC request is
        held until :meth:`step` answers it; with ``advance`` a held request is answered
        first (time goes on while waiting)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if advance and self.pending is not None:
                self.step()
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            self.log.append(m)
            if m.get_type() == "TIMESYNC" and m.tc1 == 0 and self.lockstep:
                self.pending = m
            return m
        return None

    def step(self) -> None:
        """Answers the held TIMESYNC request: the SITL runs the next frame."""
        m, self.pending = self.pending, None
        self.frames += 1
        self.on_frame(m)
        self.mav.timesync_send(self.frames, m.ts1)

    def on_frame(self, m) -> None:
        """Hook: called before answering each lock-step frame (the SITL is waiting)."""

    def wait(self, kind: str, timeout: float = 5.0, cond=lambda m: True, advance: bool = True):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.recv(max(0.01, end - time.monotonic()), advance)
            if m is not None and m.get_type() == kind and cond(m):
                return m
        raise AssertionError(f"no {kind} within {timeout} s")

    def run_frames(self, n: int, timeout: float = 30.0) -> None:
        """Lock-step: lets the SITL advance ``n`` frames."""
        end = time.monotonic() + timeout
        for _ in range(n):
            while self.pending is None:
                assert time.monotonic() < end, f"the SITL did not reach the next frame in {timeout} s"
                self.recv(1.0, advance=False)
            self.step()

    def close(self) -> None:
        self.conn.close()


class Running:
    def __init__(self, cfg: SitlConfig):
        self.sitl = Sitl(cfg)
        self.result: dict | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.result = self.sitl.run()

    def stop(self) -> None:
        self.sitl.stop()
        self.thread.join(timeout=10)
        self.sitl.close()


@pytest.fixture
def sitl_factory(tmp_path):
    started: list[tuple[Running, Client]] = []

    def start(lockstep: bool = True, client_sysid: int = GCS_SYSID, **kw) -> tuple[Running, Client]:
        port = free_udp_port()
        client = Client(port, client_sysid, lockstep)
        kw.setdefault("tlog", tmp_path / f"sitl{len(started)}.tlog")
        kw.setdefault("status_every_s", 0.0)
        cfg = SitlConfig(mavlink=f"udpout:127.0.0.1:{port}", speed="lockstep" if lockstep else "20", **kw)
        run = Running(cfg)
        started.append((run, client))
        return run, client

    yield start
    for run, client in started:
        run.stop()
        client.close()

"""``aquashield bench sitl``: lock-step SITL speed with a trivial controller.

The SITL runs as its own process on loopback UDP in lock-step mode. The controller,
in this process, answers every frame's TIMESYNC after sending one RC_CHANNELS_OVERRIDE
(both paddles ahead), which is the least work a real controller can do per frame. The
figure is simulated seconds per wall second over the run, with the full telemetry
set streaming (about 60 messages per simulated second).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from aquashield.core.mavlink import free_udp_port


class BenchError(RuntimeError):
    """The SITL under test stopped answering."""


@dataclass(frozen=True)
class SitlBenchResult:
    simulated_s: float
    wall_s: float
    frames: int
    messages: int

    @property
    def speed(self) -> float:
        return self.simulated_s / self.wall_s

    def table(self) -> str:
        return (f"lock-step SITL, trivial controller: {self.frames} frames ({self.simulated_s:.0f} s simulated) "
                f"in {self.wall_s:.2f} s wall\n"
                f"  speed {self.speed:.1f} simulated s per wall s ({1e3 * self.wall_s / self.frames:.2f} ms "
                f"per 0.1 s frame), {self.messages / self.wall_s:.0f} telemetry messages/s received")


def run_sitl_bench(seconds: float = 60.0, scenario: str = "evaluation") -> SitlBenchResult:
    port = free_udp_port()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190,
                                        dialect="ardupilotmega")
    frames = round(seconds * 10)
    proc = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "sitl", "--mavlink",
                             f"udpout:127.0.0.1:{port}", "--speed", "lockstep", "--scenario", scenario,
                             "--duration", str(seconds + 1), "--tlog", "", "--status-every", "0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        answered = messages = 0
        t0 = None
        deadline = time.monotonic() + 120 + 10 * seconds
        while answered < frames:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise BenchError(f"the SITL stopped answering after {answered} frames: "
                                   f"{proc.stderr.read().decode() if proc.poll() is not None else 'time-out'}")
            m = client.recv_match(blocking=True, timeout=1.0)
            if m is None:
                continue
            messages += 1
            if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                if t0 is None:
                    t0 = time.perf_counter()
                    client.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
                client.mav.rc_channels_override_send(1, 1, 1900, 0, 1900, 0, 0, 0, 0, 0)
                answered += 1
                client.mav.timesync_send(answered, m.ts1)
        wall = time.perf_counter() - t0
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        client.close()
    return SitlBenchResult(frames * 0.1, wall, frames, messages)

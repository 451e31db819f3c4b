"""ArduPilot SITL's JSON physics backend, served by the FMU boat (``aquashield sitl --ardupilot-json``).

ArduPilot's ``libraries/SITL/SIM_JSON`` (``sim_vehicle.py -v Rover --model JSON``)
sends, for every physics frame, a little-endian binary servo packet to UDP port 9002::

    uint16 magic        18458 (16 channels) or 29569 (32 channels)
    uint16 frame_rate   physics frames per second
    uint32 frame_count  increments by one per frame
    uint16 pwm[16|32]   servo outputs in microseconds

and expects a JSON object back, one line, with the state after ``1 / frame_rate``
seconds: ``timestamp`` (s), ``imu.gyro`` (rad/s, body FRD), ``imu.accel_body``
(m/s^2, body FRD, gravity included), ``position`` (m, NED from the origin),
``attitude`` (roll, pitch, yaw in rad) and ``velocity`` (m/s, NED).

The boat is configured as a skid-steer Rover: SERVO1 = throttle left (function 73),
SERVO3 = throttle right (74), PWM 1100..1500..1900 = full astern .. stop .. full ahead.
A frame count that goes backwards restarts the simulation (ArduPilot restarted); a
repeated frame count is answered with the unchanged state; a malformed packet is
counted and ignored.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass

import numpy as np

from aquashield.core.contract import pwm_to_power
from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest
from aquashield.sim_fmu.scenario import Scenario, load_scenario

MAGIC_16, MAGIC_32 = 18458, 29569
GRAVITY = 9.80665
_HEADER = struct.Struct("<HHI")


def servo_power(pwm: int) -> float:
    """Motor power of a servo output; 0 µs means the output is disabled (motor off)."""
    return 0.0 if pwm == 0 else pwm_to_power(pwm)


def parse_servo_packet(data: bytes) -> tuple[int, int, tuple[int, ...]]:
    """(frame_rate, frame_count, pwm) of one servo packet; ValueError names what is wrong."""
    if len(data) < _HEADER.size:
        raise ValueError(f"servo packet of {len(data)} bytes is shorter than its {_HEADER.size}-byte header")
    magic, rate, count = _HEADER.unpack_from(data)
    channels = {MAGIC_16: 16, MAGIC_32: 32}.get(magic)
    if channels is None:
        raise ValueError(f"servo packet magic {magic} is neither {MAGIC_16} (16 channels) nor {MAGIC_32} (32)")
    if len(data) != _HEADER.size + 2 * channels:
        raise ValueError(f"servo packet with magic {magic} must be {_HEADER.size + 2 * channels} bytes, "
                         f"got {len(data)}")
    if not 1 <= rate <= 10_000:
        raise ValueError(f"servo packet frame_rate {rate} outside 1..10000 Hz")
    return rate, count, struct.unpack_from(f"<{channels}H", data, _HEADER.size)


@dataclass(frozen=True)
class JsonBackendConfig:
    scenario: str | Scenario = "evaluation"
    port: int = 9002
    seed: int = 0
    duration_s: float | None = None
    """Stop after this much simulated time (None = until interrupted)."""
    host: str = "0.0.0.0"


class JsonBackend:
    def __init__(self, cfg: JsonBackendConfig):
        self.cfg = cfg
        self.scenario = load_scenario(cfg.scenario)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((cfg.host, cfg.port))
        self.fmu: BatchFmu | None = None
        self.rate = 0
        self.last_count: int | None = None
        self.bad_packets = 0
        self.frames = 0
        self._state: bytes = b""
        self._prev_vel = np.zeros(2)
        self._stop = False

    def stop(self, *_args) -> None:
        """Makes :meth:`serve` return within half a second."""
        self._stop = True

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def _restart(self, rate: int) -> None:
        if self.fmu is not None:
            self.fmu.close()
        self.rate = rate
        self.scenario.require_fixed_layout("the ArduPilot JSON backend")
        self.fmu = BatchFmu.open(1, self.scenario.fmu_parameters(), step_size_s=1.0 / rate)
        st = self.scenario.start
        n, e, h = st.poses[0] if st.poses else (0.0, 0.0, 0.0)
        self.fmu.request_resets([ResetRequest(0, n, e, math.radians(h), self.cfg.seed)])
        self.fmu.step()
        self._t0 = self.fmu.time_s
        self._prev_vel = np.zeros(2)

    def _out(self, name: str) -> float:
        return float(self.fmu.outputs[0, self.fmu.out_index[name]])

    def state_json(self) -> bytes:
        psi, u, v, r = (self._out(k) for k in ("heading", "surgeSpeed", "swaySpeed", "yawRate"))
        vn, ve = u * math.cos(psi) - v * math.sin(psi), u * math.sin(psi) + v * math.cos(psi)
        dt = 1.0 / self.rate
        an, ae = (np.array([vn, ve]) - self._prev_vel) / dt
        self._prev_vel = np.array([vn, ve])
        ax = an * math.cos(psi) + ae * math.sin(psi)  # NED acceleration in the body frame
        ay = -an * math.sin(psi) + ae * math.cos(psi)
        state = {"timestamp": round(self.fmu.time_s - self._t0, 9),
                 "imu": {"gyro": [0.0, 0.0, r], "accel_body": [ax, ay, -GRAVITY]},
                 "position": [self._out("north"), self._out("east"), 0.0],
                 "attitude": [0.0, 0.0, math.remainder(psi, 2 * math.pi)],
                 "velocity": [vn, ve, 0.0]}
        return ("\n" + json.dumps(state) + "\n").encode()

    def handle(self, data: bytes) -> bytes | None:
        """The reply to one datagram, or None when it is malformed."""
        try:
            rate, count, pwm = parse_servo_packet(data)
        except ValueError as e:
            self.bad_packets += 1
            if self.bad_packets <= 5:
                print(f"json backend: ignored a packet: {e}", file=sys.stderr)
            return None
        if self.fmu is None or rate != self.rate or (self.last_count is not None and count < self.last_count):
            self._restart(rate)
            self.last_count = None
        if self.last_count is not None and count == self.last_count:
            return self._state  # a repeated frame: same answer, no step
        self.fmu.inputs[0] = (servo_power(pwm[0]), servo_power(pwm[2]))
        self.fmu.step()
        self.frames += 1
        self.last_count = count
        self._state = self.state_json()
        return self._state

    def serve(self) -> None:
        self.sock.settimeout(0.5)
        print(f"json backend: waiting for ArduPilot servo packets on UDP {self.address[0]}:{self.address[1]}",
              flush=True)
        start = time.monotonic()
        while not self._stop:
            if self.cfg.duration_s is not None and self.fmu is not None and \
                    self.fmu.time_s - self._t0 >= self.cfg.duration_s:
                break
            try:
                data, addr = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            reply = self.handle(data)
            if reply is not None:
                self.sock.sendto(reply, addr)
        print(f"json backend: {self.frames} frames in {time.monotonic() - start:.1f} s wall, "
              f"{self.bad_packets} malformed packets ignored", flush=True)

    def close(self) -> None:
        self.sock.close()
        if self.fmu is not None:
            self.fmu.close()


def run_json_backend(cfg: JsonBackendConfig) -> None:
    backend = JsonBackend(cfg)
    signal.signal(signal.SIGTERM, backend.stop)
    try:
        backend.serve()
    except KeyboardInterrupt:
        pass
    finally:
        backend.close()

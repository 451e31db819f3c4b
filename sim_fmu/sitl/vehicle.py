"""The simulated boat behind the SITL: one FMU boat, ArduPilot Rover's modes and failsafe.

:class:`Vehicle` owns the FMU (one boat, stepped by fmpy at the 10 Hz control period)
and everything an autopilot decides: armed state, mode, the motor commands each mode
produces, the stored mission and the failsafe. It knows nothing about MAVLink; the
server turns messages into calls here and the state here into telemetry.

Modes (ArduPilot Rover numbers): MANUAL drives the motors from the pilot's two paddles
(RC1 left, RC3 right); HOLD stops both motors; AUTO sails the stored mission's
waypoints (item 0 is home, as in ArduPilot); GUIDED sails to one position target.
Auto and Guided use a heading controller on the bearing to the waypoint at WP_SPEED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from aquashield.core.contract import CONTROL_PERIOD_S, power_to_pwm, pwm_to_power, wrap_pi
from aquashield.core.geodesy import geodetic_to_ned, ned_to_geodetic
from aquashield.sim_fmu.fmu import ALL_OUTPUTS, BatchFmu, ResetRequest
from aquashield.sim_fmu.scenario import Faults, Scenario
from aquashield.sim_fmu.sitl.params import ParamStore


class Mode(IntEnum):
    """ArduPilot Rover custom modes this vehicle supports."""

    MANUAL = 0
    HOLD = 4
    AUTO = 10
    GUIDED = 15


@dataclass(frozen=True)
class Waypoint:
    """One stored mission item (MAVLink MISSION_ITEM_INT fields)."""

    seq: int
    frame: int
    command: int
    lat_e7: int
    lon_e7: int
    alt_m: float
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    autocontinue: int = 1


@dataclass
class Events:
    """What happened during one frame, for the server to report."""

    reached: list[int] = field(default_factory=list)
    texts: list[str] = field(default_factory=list)
    mode_changed: bool = False


class Vehicle:
    """One FMU boat with an autopilot's state. Call :meth:`step` once per 0.1 s frame."""

    def __init__(self, scenario: Scenario, params: ParamStore, seed: int, start: tuple[float, float, float],
                 faults: Faults | None = None):
        scenario.require_fixed_layout("the SITL")
        self.scenario = scenario
        self.params = params
        self.faults = faults if faults is not None else scenario.faults
        self.fmu = BatchFmu.open(1, scenario.fmu_parameters(), ALL_OUTPUTS, CONTROL_PERIOD_S)
        self._o = self.fmu.out_index
        self.origin = (scenario.sensors.origin_lat_deg, scenario.sensors.origin_lon_deg)
        n, e, h = start
        self.fmu.request_resets([ResetRequest(0, n, e, h, seed)])
        self.fmu.step()  # applies the pose; nothing moves
        self.time_s = 0.0
        self.armed = False
        self.mode = Mode.MANUAL
        self.motors = np.zeros(2)
        self.rc = {1: 0, 3: 0}  # overridden PWM per channel (0 = released)
        self._rc_time = -math.inf
        self._command_time = -math.inf
        self.failsafe = False
        self.mission: list[Waypoint] = []
        self.mission_current = 0
        self.guided_target: tuple[float, float] | None = None
        self.home = self.geodetic(n, e)
        self.collisions = 0
        self._in_contact = False

    def close(self) -> None:
        self.fmu.close()

    # ---------------------------------------------------------------- geometry
    def out(self, name: str) -> float:
        return float(self.fmu.outputs[0, self._o[name]])

    def geodetic(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Latitude and longitude (deg) of a local NED point (flat-earth, as the FMU's GPS)."""
        return ned_to_geodetic(north_m, east_m, *self.origin)

    def local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """The inverse of :meth:`geodetic`."""
        return geodetic_to_ned(lat_deg, lon_deg, *self.origin)

    @property
    def position(self) -> tuple[float, float]:
        return self.out("north"), self.out("east")

    @property
    def velocity_ned(self) -> tuple[float, float]:
        u, v, psi = self.out("surgeSpeed"), self.out("swaySpeed"), self.out("heading")
        return u * math.cos(psi) - v * math.sin(psi), u * math.sin(psi) + v * math.cos(psi)

    def lidar_m(self) -> np.ndarray:
        i = self._o["lidar[0]"]
        ranges = self.fmu.outputs[0, i:i + 15] + self.faults.lidar_bias_m
        return np.clip(ranges, 0.0, self.scenario.sensors.lidar_range_m)

    def gps_down(self) -> bool:
        return any(a <= self.time_s < b for a, b in self.faults.gps_dropouts)

    def lidar_down(self) -> bool:
        return any(a <= self.time_s < b for a, b in self.faults.lidar_dropouts)

    def gps_fix(self) -> tuple[float, float, float]:
        """(lat, lon, fix time) of the latest FMU GPS fix, with the configured bias."""
        lat, lon = self.out("gpsLatitude"), self.out("gpsLongitude")
        bn, be = self.faults.gps_bias_north_m, self.faults.gps_bias_east_m
        if bn or be:
            n, e = self.local(lat, lon)
            lat, lon = self.geodetic(n + bn, e + be)
        return lat, lon, self.out("gpsFixTime")

    # ------------------------------------------------------------------ inputs
    def _rc_table(self, channel: int) -> tuple[float, float, float]:
        return tuple(self.params[f"RC{channel}_{k}"] for k in ("MIN", "TRIM", "MAX"))

    def pwm_to_power(self, channel: int, pwm: int) -> float:
        return pwm_to_power(pwm, *self._rc_table(channel))

    def power_to_pwm(self, channel: int, power: float) -> int:
        return power_to_pwm(power, *self._rc_table(channel))

    def rc_override(self, pwm_left: int | None, pwm_right: int | None) -> None:
        """Paddle PWM from the GCS; None leaves a channel as it is, 0 releases it."""
        for ch, pwm in ((1, pwm_left), (3, pwm_right)):
            if pwm is not None:
                self.rc[ch] = pwm
        self._rc_time = self.time_s
        self._command_time = self.time_s

    def arm(self, armed: bool, force: bool = False) -> str | None:
        """Arms or disarms; returns the refusal reason, or None."""
        if armed and not force and self.params["ARMING_CHECK"] and self.gps_down():
            return "PreArm: GPS has no fix"
        self.armed = armed
        if not armed:
            self.motors[:] = 0.0
        else:
            self._command_time = self.time_s
        return None

    def set_mode(self, mode: int) -> str | None:
        """Changes mode; returns the refusal reason, or None."""
        try:
            m = Mode(mode)
        except ValueError:
            return f"mode {mode} is not supported; use one of {[f'{x.name}={x.value}' for x in Mode]}"
        if m is Mode.AUTO and len(self.mission) < 2:
            return "Auto needs a mission with at least one waypoint after home"
        if m is Mode.GUIDED and self.guided_target is None:
            n, e = self.position  # Guided without a target holds position
            self.guided_target = (n, e)
        if m is Mode.AUTO and self.mission_current < 1:
            self.mission_current = 1
        self.mode = m
        self.failsafe = False
        self._command_time = self.time_s
        return None

    def reposition(self, lat_deg: float, lon_deg: float) -> None:
        """DO_REPOSITION: sail to the point in Guided."""
        self.guided_target = self.local(lat_deg, lon_deg)
        self.mode = Mode.GUIDED
        self.failsafe = False

    # ------------------------------------------------------------------ frames
    def _rc_valid(self) -> bool:
        timeout = self.params["RC_OVERRIDE_TIME"]
        return timeout < 0 or self.time_s - self._rc_time <= timeout

    def _steer_to(self, north: float, east: float) -> np.ndarray:
        n, e = self.position
        bearing = math.atan2(east - e, north - n)
        err = float(wrap_pi(np.asarray(bearing - self.out("heading"))))
        throttle = self.params["WP_SPEED"] / 3.0 * max(0.0, math.cos(err)) ** 2
        steer = float(np.clip(1.5 * err - 0.8 * self.out("yawRate"), -1.0, 1.0))
        # Turning to starboard (positive err) needs more port thrust.
        return np.clip(np.array([throttle + steer, throttle - steer]), -1.0, 1.0)

    def _distance(self, north: float, east: float) -> float:
        n, e = self.position
        return math.hypot(north - n, east - e)

    def _motor_command(self, ev: Events) -> np.ndarray:
        if not self.armed or self.mode is Mode.HOLD:
            return np.zeros(2)
        if self.mode is Mode.MANUAL:
            fs_on = self.params["FS_ACTION"] > 0
            if fs_on and self.time_s - self._command_time > self.params["FS_TIMEOUT"]:
                self.failsafe = True
                self.mode = Mode.HOLD
                ev.mode_changed = True
                ev.texts.append(f"Failsafe: no motor command for {self.params['FS_TIMEOUT']:g} s, Hold")
                return np.zeros(2)
            if not self._rc_valid():
                return np.zeros(2)
            return np.array([self.pwm_to_power(1, self.rc[1]) if self.rc[1] else 0.0,
                             self.pwm_to_power(3, self.rc[3]) if self.rc[3] else 0.0])
        if self.mode is Mode.GUIDED:
            tn, te = self.guided_target
            if self._distance(tn, te) <= self.params["WP_RADIUS"]:
                return np.zeros(2)
            return self._steer_to(tn, te)
        # AUTO
        while self.mission_current < len(self.mission):
            wp = self.mission[self.mission_current]
            tn, te = self.local(wp.lat_e7 * 1e-7, wp.lon_e7 * 1e-7)
            if self._distance(tn, te) > self.params["WP_RADIUS"]:
                return self._steer_to(tn, te)
            ev.reached.append(wp.seq)
            self.mission_current += 1
        self.mode = Mode.HOLD
        ev.mode_changed = True
        ev.texts.append("Mission complete, Hold")
        return np.zeros(2)

    def step(self) -> Events:
        """Decides the motor commands, advances the FMU by one control period."""
        ev = Events()
        self.motors = self._motor_command(ev)
        self.fmu.inputs[0] = self.motors
        self.fmu.step()
        self.time_s = self.fmu.time_s - CONTROL_PERIOD_S  # the first step only applied the start pose
        contact = self.out("clearance") <= 0.0
        if contact and not self._in_contact:
            self.collisions += 1
            ev.texts.append(f"Collision at ({self.out('north'):.1f}, {self.out('east'):.1f}) m")
        self._in_contact = contact
        return ev

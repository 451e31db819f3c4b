"""The SITL vehicle's parameters: a small, documented subset of ArduPilot Rover's.

Names, meanings and defaults follow ArduPilot Rover 4.7 where the parameter exists
there, so ground stations and scripts written for a real boat read and write them
unchanged. Values travel as MAVLink PARAM_VALUE floats with the type given here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    lo: float
    hi: float
    mav_type: int
    description: str
    read_only: bool = False

    @property
    def integer(self) -> bool:
        return self.mav_type != mavlink.MAV_PARAM_TYPE_REAL32


_I8, _I16, _I32, _F = (mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32,
                       mavlink.MAV_PARAM_TYPE_REAL32)

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("MAV_SYSID", 1, 1, 255, _I16, "This vehicle's MAVLink system id (set with --sysid; needs a restart)",
              read_only=True),
    ParamSpec("MAV_GCS_SYSID", 255, 1, 255, _I16,
              "Only RC_CHANNELS_OVERRIDE and MANUAL_CONTROL from this system id are acted on; set it to the "
              "companion computer's id to let it drive"),
    ParamSpec("FRAME_CLASS", 2, 2, 2, _I8, "Frame class: 2 = boat", read_only=True),
    ParamSpec("PILOT_STEER_TYPE", 1, 1, 1, _I8,
              "Pilot input: 1 = two paddles (RC1 left motor, RC3 right motor)", read_only=True),
    ParamSpec("SERVO1_FUNCTION", 73, 73, 73, _I16, "Output 1: 73 = throttle left", read_only=True),
    ParamSpec("SERVO3_FUNCTION", 74, 74, 74, _I16, "Output 3: 74 = throttle right", read_only=True),
    ParamSpec("RC1_MIN", 1100, 800, 2200, _I16, "RC1 (left paddle) PWM for full astern"),
    ParamSpec("RC1_TRIM", 1500, 800, 2200, _I16, "RC1 PWM for motor off"),
    ParamSpec("RC1_MAX", 1900, 800, 2200, _I16, "RC1 PWM for full ahead"),
    ParamSpec("RC3_MIN", 1100, 800, 2200, _I16, "RC3 (right paddle) PWM for full astern"),
    ParamSpec("RC3_TRIM", 1500, 800, 2200, _I16, "RC3 PWM for motor off"),
    ParamSpec("RC3_MAX", 1900, 800, 2200, _I16, "RC3 PWM for full ahead"),
    ParamSpec("RC_OVERRIDE_TIME", 3.0, -1.0, 120.0, _F,
              "Seconds an RC override stays valid without a refresh (-1 = forever)"),
    ParamSpec("FS_ACTION", 2, 0, 2, _I8,
              "Failsafe action when motor commands stop: 0 = none, 1 = RTL (done as Hold here), 2 = Hold"),
    ParamSpec("FS_TIMEOUT", 1.5, 0.1, 60.0, _F,
              "Seconds without a motor command (armed, Manual) before the failsafe acts"),
    ParamSpec("WP_RADIUS", 2.0, 0.1, 100.0, _F, "Waypoint acceptance radius (m) in Auto and Guided"),
    ParamSpec("WP_SPEED", 2.0, 0.1, 3.0, _F, "Target speed (m/s) in Auto and Guided"),
    ParamSpec("ARMING_CHECK", 1, 0, 1, _I8, "1 = refuse to arm without a GPS fix; 0 = no checks"),
)
SPECS = {p.name: p for p in PARAMS}


class ParamError(ValueError):
    """A parameter write was refused; the message names the value and the valid range."""


class ParamStore:
    """Current values, validated on every write."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self._values = {p.name: float(p.default) for p in PARAMS}
        for name, value in (overrides or {}).items():
            self._check(name, value)
            self._values[name] = float(value)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def __len__(self) -> int:
        return len(PARAMS)

    @staticmethod
    def index(name: str) -> int:
        return next(i for i, p in enumerate(PARAMS) if p.name == name)

    def _check(self, name: str, value: float) -> ParamSpec:
        spec = SPECS.get(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}; this vehicle has {sorted(SPECS)}")
        if not math.isfinite(value) or not spec.lo <= value <= spec.hi:
            raise ParamError(f"{name} = {value} is outside [{spec.lo:g}, {spec.hi:g}]")
        if spec.integer and value != round(value):
            raise ParamError(f"{name} = {value} must be a whole number")
        return spec

    def set(self, name: str, value: float) -> None:
        spec = self._check(name, value)
        if spec.read_only and value != self._values[name]:
            raise ParamError(f"{name} is read-only on this vehicle ({spec.description})")
        self._values[name] = float(value)

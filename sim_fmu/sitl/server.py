"""``aquashield sitl``: the FMU boat as an ArduPilot-Rover-like MAVLink 2 vehicle.

The loop runs in 0.1 s frames of simulated time. Each frame it handles the messages
that arrived, steps the :class:`~aquashield.sim_fmu.sitl.vehicle.Vehicle`, and sends the telemetry
that is due. Pacing:

* ``realtime`` / ``N``: simulated time runs at 1x / N x the wall clock;
* ``lockstep``: after each frame's telemetry the vehicle sends TIMESYNC with
  ``tc1 = 0`` and ``ts1`` = the frame's simulated time in ns; the next frame starts
  only once a peer has answered with a TIMESYNC carrying that ``ts1`` and a non-zero
  ``tc1`` (the MAVLink TIMESYNC reply). Commands that arrive before the answer act in
  the next frame, so one seed and one controller give one trajectory, bit for bit.

Telemetry streams (frame-aligned, simulated time): HEARTBEAT, SYS_STATUS and
MISSION_CURRENT 1 Hz; ATTITUDE, SCALED_IMU, OBSTACLE_DISTANCE and SERVO_OUTPUT_RAW
10 Hz; VFR_HUD 5 Hz; GPS_RAW_INT and GLOBAL_POSITION_INT at every new FMU GPS fix;
HOME_POSITION 0.2 Hz. MAV_CMD_SET_MESSAGE_INTERVAL changes any of them.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aquashield.core.files import write_atomic
from aquashield.core.mavlink import encode_obstacle_distance, mavlink, whole_number
from aquashield.sim_fmu.scenario import Faults, Scenario, StartMode, load_scenario
from aquashield.sim_fmu.sitl.link import Link
from aquashield.sim_fmu.sitl.params import PARAMS, SPECS, ParamError, ParamStore
from aquashield.sim_fmu.sitl.vehicle import Mode, Vehicle, Waypoint

FRAME_S = 0.1
FRAMES_PER_S = 10
MAG_HORIZONTAL_MGAUSS = 200.0
"""Horizontal field strength in the simulated SCALED_IMU (heading = atan2(-ymag, xmag))."""
MAG_DOWN_MGAUSS = 400.0
FTP_NAK, FTP_ERR_UNKNOWN_COMMAND = 129, 7
VERSION = (0, 1, 0)
UINT32_MAX = 2**32 - 1
MAX_MSG_ID = 2**24 - 1  # MAVLink 2 message ids are 24-bit

_DEFAULT_HZ = {"HEARTBEAT": 1, "SYS_STATUS": 1, "MISSION_CURRENT": 1, "ATTITUDE": 10, "SCALED_IMU": 10,
               "OBSTACLE_DISTANCE": 10, "SERVO_OUTPUT_RAW": 10, "VFR_HUD": 5, "HOME_POSITION": 0.2}
_GPS_STREAMS = ("GPS_RAW_INT", "GLOBAL_POSITION_INT")


@dataclass(frozen=True)
class SitlConfig:
    scenario: str | Path | Scenario = "evaluation"
    """Scenario (name or TOML path): arena, obstacles, sea, sensors, start pose, faults."""
    mavlink: str = "udpout:127.0.0.1:14550"
    """pymavlink connection URL."""
    speed: str = "realtime"
    """``realtime``, a speed-up factor such as ``5``, or ``lockstep``."""
    seed: int = 0
    """Seeds the sea, the sensor noise, a random start pose and the fault injection."""
    sysid: int = 1
    """This vehicle's MAVLink system id (MAV_SYSID)."""
    params: dict[str, float] = field(default_factory=dict)
    """Parameter values at start-up (e.g. ``{"MAV_GCS_SYSID": 42}``)."""
    faults: Faults | None = None
    """Overrides the scenario's ``[faults]``."""
    tlog: Path | None = Path("sitl.tlog")
    """Telemetry log of everything sent and received; None = none."""
    duration_s: float | None = None
    """Stop after this much simulated time; None = run until SIGINT/SIGTERM."""
    status_every_s: float = 5.0
    """Wall seconds between status lines (0 = only at exit)."""
    status_file: Path | None = None
    """Also write the status as JSON here (atomically) at every status line."""
    lockstep_timeout_s: float = 30.0
    """Lock-step: give up (and stop) after this long without an answer; 0 = wait forever."""
    signing_key: bytes | None = None
    """MAVLink 2 signing key (32 bytes): sign all output, drop unsigned or badly signed input."""
    start: tuple[float, float, float] | None = None
    """Start pose (north m, east m, heading deg); None = the scenario's start."""
    stop_on_collision: bool = False
    """End the run at the first collision (the frame of the contact is the last)."""

    def validate(self) -> None:
        if self.speed != "lockstep" and self.speed != "realtime":
            try:
                s = float(self.speed)
            except ValueError:
                raise ValueError(f"speed={self.speed!r}; use realtime, lockstep or a factor such as 5") from None
            if not (s > 0 and math.isfinite(s)):
                raise ValueError(f"speed={self.speed!r} must be a positive factor")
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid={self.sysid} must be in 1..255")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s={self.duration_s} must be positive")


def _start_pose(scenario: Scenario, seed: int) -> tuple[float, float, float]:
    st = scenario.start
    if st.mode is StartMode.FIXED:
        n, e, h = st.poses[0]
        return n, e, math.radians(h)
    rng = np.random.default_rng(seed)
    n, e = scenario.sample_free_point(rng, st.clearance_m)
    return n, e, float(rng.uniform(-math.pi, math.pi))


class Sitl:
    def __init__(self, cfg: SitlConfig):
        cfg.validate()
        self.cfg = cfg
        self.scenario = load_scenario(cfg.scenario)
        faults = cfg.faults if cfg.faults is not None else self.scenario.faults
        faults.validate("faults")
        params = dict(cfg.params)
        params.setdefault("MAV_SYSID", cfg.sysid)
        self.params = ParamStore(params)
        self.sysid = cfg.sysid
        if cfg.start is not None:
            n, e, h = cfg.start
            clear = float(self.scenario.point_clearance(np.array([n]), np.array([e]))[0])
            if clear < 1.2:
                raise ValueError(f"start ({n}, {e}) leaves the hull touching an obstacle or wall "
                                 f"(clearance {clear:.2f} m); pick a point at least 1.2 m clear")
            pose = (n, e, math.radians(h))
        else:
            pose = _start_pose(self.scenario, cfg.seed)
        self.vehicle = Vehicle(self.scenario, self.params, cfg.seed, pose, faults)
        self.link = Link(cfg.mavlink, cfg.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, faults, cfg.seed, cfg.tlog,
                         cfg.signing_key)
        self.mav = self.link.conn.mav
        self.frame = 0
        self._every = {name: max(1, round(FRAMES_PER_S / hz)) for name, hz in _DEFAULT_HZ.items()}
        self._gps_every_fix = {name: True for name in _GPS_STREAMS}
        self._last_fix = -1.0
        self._stop = False
        self._awaiting: int | None = None  # lock-step: ts1 of the TIMESYNC awaiting its answer
        self._deferred: list = []  # lock-step: messages that arrived after the answer
        self._upload: dict | None = None
        self.peers: dict[tuple[int, int], float] = {}
        self.texts: list[str] = []
        self.t0_wall = time.monotonic()
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat, "RC_CHANNELS_OVERRIDE": self._on_rc_override,
            "MANUAL_CONTROL": self._on_manual_control, "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command, "SET_MODE": self._on_set_mode,
            "PARAM_REQUEST_LIST": self._on_param_list, "PARAM_REQUEST_READ": self._on_param_read,
            "PARAM_SET": self._on_param_set, "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item, "MISSION_ITEM": self._on_mission_item,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request, "MISSION_REQUEST": self._on_mission_request,
            "MISSION_CLEAR_ALL": self._on_mission_clear, "MISSION_SET_CURRENT": self._on_mission_set_current,
            "MISSION_ACK": lambda m: None, "TIMESYNC": self._on_timesync,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp, "SET_POSITION_TARGET_GLOBAL_INT": self._on_position_target,
            "REQUEST_DATA_STREAM": lambda m: None, "SYSTEM_TIME": lambda m: None,
        }

    # ----------------------------------------------------------------- helpers
    @property
    def time_s(self) -> float:
        return self.frame * FRAME_S

    @property
    def boot_ms(self) -> int:
        return self.frame * 100

    def send(self, msg) -> None:
        self.link.send(msg, self.time_s)

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.texts.append(text)
        self.send(self.mav.statustext_encode(severity, text[:50].encode()))

    def _targets_us(self, m, has_component: bool = True) -> bool:
        """Whether a targeted message is addressed to this vehicle (0 = broadcast); counts misses."""
        sys_ok = m.target_system in (0, self.sysid)
        comp = getattr(m, "target_component", 0) if has_component else 0
        comp_ok = comp in (0, mavlink.MAV_COMP_ID_AUTOPILOT1)
        if not (sys_ok and comp_ok):
            self.link.stats.wrong_target += 1
            return False
        return True

    # ---------------------------------------------------------------- handlers
    def handle(self, m) -> None:
        kind = m.get_type()
        if hasattr(m, "target_system") and not self._targets_us(m, hasattr(m, "target_component")):
            return
        h = self._handlers.get(kind)
        if h is not None:
            h(m)

    def _on_heartbeat(self, m) -> None:
        self.peers[(m.get_srcSystem(), m.get_srcComponent())] = time.monotonic()

    def _from_gcs(self, m) -> bool:
        if m.get_srcSystem() != int(self.params["MAV_GCS_SYSID"]):
            self.link.stats.unauthorised += 1
            return False
        return True

    def _on_rc_override(self, m) -> None:
        if not self._from_gcs(m):
            return
        # UINT16_MAX (and 0 on channels 1..8 in MAVLink 1 usage) leave a channel alone / release it.
        left = None if m.chan1_raw == 65535 else m.chan1_raw
        right = None if m.chan3_raw == 65535 else m.chan3_raw
        self.vehicle.rc_override(left, right)

    def _on_manual_control(self, m) -> None:
        if not self._from_gcs(m):
            return
        v = self.vehicle
        left = v.power_to_pwm(1, float(np.clip(m.y / 1000.0, -1, 1)))
        right = v.power_to_pwm(3, float(np.clip(m.z / 1000.0, -1, 1)))
        v.rc_override(left, right)

    def _ack(self, m, result: int) -> None:
        self.send(self.mav.command_ack_encode(m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _on_command(self, m) -> None:
        v, c = self.vehicle, m.command
        ok, denied, unsupported = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED,
                                   mavlink.MAV_RESULT_UNSUPPORTED)
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            reason = v.arm(m.param1 > 0.5, force=abs(m.param2 - 21196) < 0.5)
            if reason:
                self.statustext(reason, mavlink.MAV_SEVERITY_CRITICAL)
            else:
                self.statustext("Arming motors" if v.armed else "Disarming motors")
            self._ack(m, denied if reason else ok)
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            mode = whole_number(m.param2, 0, UINT32_MAX)
            if mode is None:
                self.statustext(f"mode {m.param2:g} is not a mode number", mavlink.MAV_SEVERITY_WARNING)
                self._ack(m, denied)
                return
            self._set_mode(m, mode)
        elif c == mavlink.MAV_CMD_MISSION_START:
            self._set_mode(m, Mode.AUTO)
        elif c == mavlink.MAV_CMD_DO_REPOSITION:
            if m.get_type() == "COMMAND_INT":
                lat, lon = m.x * 1e-7, m.y * 1e-7
            else:
                lat, lon = m.param5, m.param6
            if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
                self._ack(m, denied)
                return
            v.reposition(lat, lon)
            self._ack(m, ok)
        elif c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = whole_number(m.param1, 0, MAX_MSG_ID)
            if msg_id is None:
                self._ack(m, denied)
                return
            self._ack(m, ok if self._send_once(msg_id) else unsupported)
        elif c == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_once(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            self._ack(m, ok)
        elif c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = whole_number(m.param1, 0, MAX_MSG_ID)
            if msg_id is None or not math.isfinite(m.param2):
                self._ack(m, denied)
                return
            self._ack(m, ok if self._set_interval(msg_id, m.param2) else unsupported)
        else:
            self.link.stats.unsupported += 1
            self._ack(m, unsupported)

    def _set_mode(self, m, mode: int) -> None:
        reason = self.vehicle.set_mode(mode)
        if reason:
            self.statustext(reason, mavlink.MAV_SEVERITY_WARNING)
        if m.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
            self._ack(m, mavlink.MAV_RESULT_DENIED if reason else mavlink.MAV_RESULT_ACCEPTED)
        self._send_stream("HEARTBEAT")

    def _on_set_mode(self, m) -> None:
        self._set_mode(m, int(m.custom_mode))

    def _on_position_target(self, m) -> None:
        if self.vehicle.mode is Mode.GUIDED:
            self.vehicle.reposition(m.lat_int * 1e-7, m.lon_int * 1e-7)

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:  # a peer's request: answer with our clock
            self.link.send(self.mav.timesync_encode(time.monotonic_ns(), m.ts1), self.time_s, exempt=True)
        elif self._awaiting is not None and m.ts1 == self._awaiting:
            self._awaiting = None

    def _on_ftp(self, m) -> None:
        self.link.stats.unsupported += 1
        req = bytes(m.payload)
        seq = int.from_bytes(req[0:2], "little")
        session, opcode = req[2], req[3]
        payload = ((seq + 1) % 65536).to_bytes(2, "little") + bytes([session, FTP_NAK, 1, opcode, 0, 0])
        payload += (0).to_bytes(4, "little") + bytes([FTP_ERR_UNKNOWN_COMMAND])
        self.send(self.mav.file_transfer_protocol_encode(0, m.get_srcSystem(), m.get_srcComponent(),
                                                         list(payload.ljust(251, b"\0"))))

    # ------------------------------------------------------------- parameters
    def _param_value(self, index: int) -> None:
        p = PARAMS[index]
        self.send(self.mav.param_value_encode(p.name.encode(), self.params[p.name], p.mav_type, len(PARAMS), index))

    def _on_param_list(self, m) -> None:
        for i in range(len(PARAMS)):
            self._param_value(i)

    def _on_param_read(self, m) -> None:
        name = m.param_id.rstrip("\0") if isinstance(m.param_id, str) else m.param_id.decode().rstrip("\0")
        if m.param_index >= 0:
            if m.param_index < len(PARAMS):
                self._param_value(m.param_index)
            return
        if name in SPECS:
            self._param_value(ParamStore.index(name))
        else:
            self.statustext(f"Unknown parameter {name}", mavlink.MAV_SEVERITY_WARNING)

    def _on_param_set(self, m) -> None:
        name = m.param_id.rstrip("\0") if isinstance(m.param_id, str) else m.param_id.decode().rstrip("\0")
        try:
            self.params.set(name, float(m.param_value))
        except ParamError as e:
            self.statustext(str(e), mavlink.MAV_SEVERITY_WARNING)
            if name not in SPECS:
                return
        self._param_value(ParamStore.index(name))  # the value now held, changed or not

    # ---------------------------------------------------------------- mission
    def _mission_ack(self, m, result: int, mission_type: int = 0) -> None:
        self.send(self.mav.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), result, mission_type))

    def _on_mission_count(self, m) -> None:
        mt = getattr(m, "mission_type", 0)
        if mt != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(m, mavlink.MAV_MISSION_UNSUPPORTED, mt)
            return
        if m.count == 0:
            self.vehicle.mission, self.vehicle.mission_current = [], 0
            self._mission_ack(m, mavlink.MAV_MISSION_ACCEPTED)
            return
        self._upload = {"count": m.count, "items": [], "peer": (m.get_srcSystem(), m.get_srcComponent()),
                        "asked": time.monotonic(), "tries": 0}
        self._request_item()

    def _request_item(self) -> None:
        u = self._upload
        sysid, compid = u["peer"]
        self.send(self.mav.mission_request_int_encode(sysid, compid, len(u["items"]), 0))
        u["asked"] = time.monotonic()

    def _on_mission_item(self, m) -> None:
        u = self._upload
        if u is None or m.seq != len(u["items"]):
            if u is not None:
                self._request_item()  # out of order: ask again for the one we need
            return
        if m.get_type() == "MISSION_ITEM":
            lat_e7, lon_e7 = round(m.x * 1e7), round(m.y * 1e7)
        else:
            lat_e7, lon_e7 = m.x, m.y
        u["items"].append(Waypoint(m.seq, m.frame, m.command, lat_e7, lon_e7, float(m.z),
                                   (m.param1, m.param2, m.param3, m.param4), m.autocontinue))
        if len(u["items"]) < u["count"]:
            self._request_item()
            return
        self.vehicle.mission = u["items"]
        self.vehicle.mission_current = 1 if len(u["items"]) > 1 else 0
        self._upload = None
        self._mission_ack(m, mavlink.MAV_MISSION_ACCEPTED)
        self.statustext(f"Mission: {len(self.vehicle.mission)} items stored")

    def _check_upload_timeout(self) -> None:
        u = self._upload
        if u is not None and time.monotonic() - u["asked"] > 1.5:
            u["tries"] += 1
            if u["tries"] > 5:
                self._upload = None
                self.statustext("Mission upload timed out", mavlink.MAV_SEVERITY_WARNING)
            else:
                self._request_item()

    def _on_mission_request_list(self, m) -> None:
        mt = getattr(m, "mission_type", 0)
        count = len(self.vehicle.mission) if mt == mavlink.MAV_MISSION_TYPE_MISSION else 0
        self.send(self.mav.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(), count, mt))

    def _on_mission_request(self, m) -> None:
        mission = self.vehicle.mission
        if getattr(m, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION or not 0 <= m.seq < len(mission):
            self._mission_ack(m, mavlink.MAV_MISSION_INVALID_SEQUENCE, getattr(m, "mission_type", 0))
            return
        w = mission[m.seq]
        current = int(m.seq == self.vehicle.mission_current)
        if m.get_type() == "MISSION_REQUEST":
            self.send(self.mav.mission_item_encode(m.get_srcSystem(), m.get_srcComponent(), w.seq, w.frame,
                                                   w.command, current, w.autocontinue, *w.params,
                                                   w.lat_e7 * 1e-7, w.lon_e7 * 1e-7, w.alt_m, 0))
        else:
            self.send(self.mav.mission_item_int_encode(m.get_srcSystem(), m.get_srcComponent(), w.seq, w.frame,
                                                       w.command, current, w.autocontinue, *w.params,
                                                       w.lat_e7, w.lon_e7, w.alt_m, 0))

    def _on_mission_clear(self, m) -> None:
        self.vehicle.mission, self.vehicle.mission_current = [], 0
        if self.vehicle.mode is Mode.AUTO:
            self.vehicle.set_mode(Mode.HOLD)
        self._mission_ack(m, mavlink.MAV_MISSION_ACCEPTED, getattr(m, "mission_type", 0))

    def _on_mission_set_current(self, m) -> None:
        if 0 <= m.seq < len(self.vehicle.mission):
            self.vehicle.mission_current = m.seq
        self._send_stream("MISSION_CURRENT")

    # -------------------------------------------------------------- telemetry
    def _set_interval(self, msg_id: int, interval_us: float) -> bool:
        entry = mavlink.mavlink_map.get(msg_id)
        name = entry.msgname if entry is not None else None
        if name in _GPS_STREAMS:
            self._gps_every_fix[name] = interval_us >= 0
            return True
        if name not in _DEFAULT_HZ:
            return False
        if interval_us < 0:
            self._every[name] = 0
        elif interval_us == 0:
            self._every[name] = max(1, round(FRAMES_PER_S / _DEFAULT_HZ[name]))
        else:
            self._every[name] = max(1, round(interval_us * 1e-6 / FRAME_S))
        return True

    def _send_once(self, msg_id: int) -> bool:
        entry = mavlink.mavlink_map.get(msg_id)
        name = entry.msgname if entry is not None else None
        if name == "AUTOPILOT_VERSION":
            caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
            ver = (VERSION[0] << 24) | (VERSION[1] << 16) | (VERSION[2] << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV
            self.send(self.mav.autopilot_version_encode(caps, ver, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                        self.sysid, [0] * 18))
            return True
        if name in _DEFAULT_HZ or name in _GPS_STREAMS:
            self._send_stream(name)
            return True
        return False

    def _base_mode(self) -> int:
        v = self.vehicle
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if v.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if v.mode in (Mode.AUTO, Mode.GUIDED):
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if v.mode is Mode.AUTO:
            flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        return flags

    def _send_stream(self, name: str) -> None:
        v, mav, t_ms, t_us = self.vehicle, self.mav, self.boot_ms, self.frame * 100_000
        heading = v.out("heading")
        if name == "HEARTBEAT":
            state = (mavlink.MAV_STATE_CRITICAL if v.failsafe else
                     mavlink.MAV_STATE_ACTIVE if v.armed else mavlink.MAV_STATE_STANDBY)
            self.send(mav.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           self._base_mode(), int(v.mode), state))
        elif name == "SYS_STATUS":
            s = mavlink
            present = (s.MAV_SYS_STATUS_SENSOR_3D_GYRO | s.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | s.MAV_SYS_STATUS_SENSOR_3D_MAG | s.MAV_SYS_STATUS_SENSOR_GPS
                       | s.MAV_SYS_STATUS_SENSOR_PROXIMITY | s.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
            health = present | s.MAV_SYS_STATUS_GEOFENCE  # as ArduPilot: the fence bit is healthy = no breach
            if v.gps_down():
                health &= ~s.MAV_SYS_STATUS_SENSOR_GPS
            if v.lidar_down():
                health &= ~s.MAV_SYS_STATUS_SENSOR_PROXIMITY
            st = self.link.stats
            total = st.rx_packets + st.lost_rx + st.rejected
            drop = round(10000 * (st.lost_rx + st.rejected) / total) if total else 0
            self.send(mav.sys_status_encode(present, present, health, 0, 12600, -1, -1, min(drop, 10000),
                                            min(st.rejected, 65535), 0, 0, 0, 0))
        elif name == "MISSION_CURRENT":
            total = max(len(v.mission) - 1, 0)
            state = (mavlink.MISSION_STATE_NO_MISSION if not v.mission else
                     mavlink.MISSION_STATE_ACTIVE if v.mode is Mode.AUTO else
                     mavlink.MISSION_STATE_COMPLETE if v.mission_current >= len(v.mission) else
                     mavlink.MISSION_STATE_NOT_STARTED)
            self.send(mav.mission_current_encode(min(v.mission_current, 65535), total, state,
                                                 int(v.mode is Mode.AUTO)))
        elif name == "ATTITUDE":
            yaw = math.remainder(heading, 2 * math.pi)
            self.send(mav.attitude_encode(t_ms, 0.0, 0.0, yaw, 0.0, 0.0, v.out("yawRate")))
        elif name == "SCALED_IMU":
            c = v.out("compassHeading")
            self.send(mav.scaled_imu_encode(t_ms, 0, 0, -1000, 0, 0, round(1000 * v.out("yawRate")),
                                            round(MAG_HORIZONTAL_MGAUSS * math.cos(c)),
                                            round(-MAG_HORIZONTAL_MGAUSS * math.sin(c)), round(MAG_DOWN_MGAUSS),
                                            0))
        elif name == "OBSTACLE_DISTANCE":
            if v.lidar_down():
                return
            self.send(encode_obstacle_distance(mav, t_us, v.lidar_m(), self.scenario.sensors.lidar_range_m))
        elif name == "SERVO_OUTPUT_RAW":
            left, right = (v.power_to_pwm(ch, float(p)) for ch, p in zip((1, 3), v.motors, strict=True))
            self.send(mav.servo_output_raw_encode(t_us & 0xFFFFFFFF, 0, left, 0, right, *([0] * 13)))
        elif name == "VFR_HUD":
            vn, ve = v.velocity_ned
            throttle = round(50 * float(np.sum(np.clip(v.motors, 0, 1))))
            self.send(mav.vfr_hud_encode(math.hypot(vn, ve), math.hypot(vn, ve),
                                         round(math.degrees(heading)) % 360, throttle, 0.0, 0.0))
        elif name == "HOME_POSITION":
            lat, lon = v.home
            self.send(mav.home_position_encode(round(lat * 1e7), round(lon * 1e7), 0, 0.0, 0.0, 0.0,
                                               [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, t_us))
        elif name in _GPS_STREAMS:
            self._send_gps(name)

    def _send_gps(self, name: str) -> None:
        v, mav = self.vehicle, self.mav
        vn, ve = v.velocity_ned
        speed = math.hypot(vn, ve)
        cog = round(math.degrees(math.atan2(ve, vn)) * 100) % 36000
        if v.gps_down():
            if name == "GPS_RAW_INT":
                self.send(mav.gps_raw_int_encode(self.frame * 100_000, mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                                 65535, 65535, 65535, 65535, 0))
            return
        lat, lon, _ = v.gps_fix()
        lat_e7, lon_e7 = round(lat * 1e7), round(lon * 1e7)
        if name == "GPS_RAW_INT":
            acc_mm = round(1000 * self.scenario.sensors.gps_noise_m)
            self.send(mav.gps_raw_int_encode(self.frame * 100_000, mavlink.GPS_FIX_TYPE_3D_FIX, lat_e7, lon_e7, 0,
                                             100, 65535, round(100 * speed), cog, 12, 0, acc_mm, 0, 0, 0, 0))
        else:
            hdg = round(math.degrees(v.out("heading")) * 100) % 36000
            self.send(mav.global_position_int_encode(self.boot_ms, lat_e7, lon_e7, 0, 0, round(100 * vn),
                                                     round(100 * ve), 0, hdg))

    def _telemetry(self) -> None:
        for name, every in self._every.items():
            if every and self.frame % every == 0:
                self._send_stream(name)
        fix_time = self.vehicle.out("gpsFixTime")
        if fix_time != self._last_fix or (self.vehicle.gps_down() and self.frame % 2 == 0):
            self._last_fix = fix_time
            for name in _GPS_STREAMS:
                if self._gps_every_fix[name]:
                    self._send_gps(name)

    # ------------------------------------------------------------------- loop
    def status(self) -> dict:
        v = self.vehicle
        n, e = v.position
        return {"time_s": round(self.time_s, 3), "wall_s": round(time.monotonic() - self.t0_wall, 3),
                "mode": v.mode.name, "armed": v.armed, "failsafe": v.failsafe,
                "north_m": round(n, 3), "east_m": round(e, 3), "heading_deg": round(math.degrees(v.out("heading")), 2),
                "collisions": v.collisions, "mission_items": len(v.mission), "mission_current": v.mission_current,
                "link": self.link.stats.as_dict()}

    def _report_status(self, final: bool = False) -> None:
        s = self.status()
        st = s["link"]
        print(f"sitl t={s['time_s']:.1f}s mode={s['mode']} armed={'yes' if s['armed'] else 'no'} "
              f"pos=({s['north_m']:.1f},{s['east_m']:.1f}) rx={st['rx_packets']} tx={st['tx_packets']} "
              f"rejected: crc={st['bad_crc']} signature={st['bad_signature']} garbage={st['bad_data']} "
              f"unknown_id={st['unknown_id']} "
              f"truncated={st['truncated']} wrong_target={st['wrong_target']} "
              f"unauthorised={st['unauthorised']} unsupported={st['unsupported']}"
              + (" (final)" if final else ""), flush=True)
        if self.cfg.status_file is not None:
            write_atomic(self.cfg.status_file, json.dumps(s, indent=1))

    def stop(self, *_args) -> None:
        self._stop = True

    def _handle_all(self, msgs) -> None:
        for m in msgs:
            self.handle(m)

    def step_frame(self, poll: bool = True) -> None:
        """Handles arrived messages (unless lock-step did), advances one frame, sends what is due."""
        if poll:
            self._handle_all(self.link.poll(self.time_s))
        self._check_upload_timeout()
        collisions = self.vehicle.collisions
        ev = self.vehicle.step()
        self.frame += 1
        if self.cfg.stop_on_collision and self.vehicle.collisions > collisions:
            self._stop = True
        for seq in ev.reached:
            self.send(self.mav.mission_item_reached_encode(seq))
        for text in ev.texts:
            self.statustext(text, mavlink.MAV_SEVERITY_WARNING)
        if ev.mode_changed:
            self._send_stream("HEARTBEAT")
        if ev.reached:
            self._send_stream("MISSION_CURRENT")
        self._telemetry()
        self.link.release(self.time_s)

    def _await_answer(self) -> bool:
        """Lock-step: sends TIMESYNC for this frame and waits for its answer."""
        ts1 = self.frame * 100_000_000
        self._awaiting = ts1
        self.link.send(self.mav.timesync_encode(0, ts1), self.time_s, exempt=True)
        asked = start = time.monotonic()
        while self._awaiting is not None and not self._stop:
            # Messages are taken in arrival order up to the answer; what came after it
            # belongs to the next frame.
            queue, self._deferred = self._deferred + self.link.poll(self.time_s, timeout_s=0.05), []
            for i, m in enumerate(queue):
                self.handle(m)
                if self._awaiting is None:
                    self._deferred = queue[i + 1:]
                    break
            now = time.monotonic()
            if self._awaiting is not None and now - asked > 1.0:
                # the controller may have joined late
                self.link.send(self.mav.timesync_encode(0, ts1), self.time_s, exempt=True)
                asked = now
            if self.cfg.lockstep_timeout_s and now - start > self.cfg.lockstep_timeout_s:
                print(f"sitl: lock-step: no TIMESYNC answer for {self.cfg.lockstep_timeout_s:g} s "
                      f"at t={self.time_s:.1f} s; stopping (answer TIMESYNC tc1=0 requests with tc1 != 0 "
                      "and the same ts1)", file=sys.stderr)
                return False
            self._maybe_status()
        return not self._stop

    def _maybe_status(self) -> None:
        every = self.cfg.status_every_s
        if every and time.monotonic() - self._last_status >= every:
            self._last_status = time.monotonic()
            self._report_status()

    def run(self) -> dict:
        """Runs until ``duration_s`` of simulated time, SIGINT/SIGTERM, or a lock-step time-out."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread: the caller stops us with stop()
                signal.signal(sig, self.stop)
        lockstep = self.cfg.speed == "lockstep"
        factor = 1.0 if self.cfg.speed in ("realtime", "lockstep") else float(self.cfg.speed)
        self.t0_wall = self._last_status = time.monotonic()
        last_frame = None if self.cfg.duration_s is None else round(self.cfg.duration_s / FRAME_S)
        try:
            self._telemetry()  # frame 0: the vehicle announces itself
            while not self._stop and (last_frame is None or self.frame < last_frame):
                if lockstep:
                    if not self._await_answer():
                        break
                    self.step_frame(poll=False)
                else:
                    self.step_frame()
                    due = self.t0_wall + self.frame * FRAME_S / factor
                    while not self._stop:
                        left = due - time.monotonic()
                        if left <= 0:
                            break
                        self._handle_all(self.link.poll(self.time_s, timeout_s=min(left, 0.02)))
                self._maybe_status()
                if self.link.tlog is not None and self.frame % FRAMES_PER_S == 0:
                    self.link.tlog.flush()
        finally:
            self._report_status(final=True)
        return self.status()

    def close(self) -> None:
        self.link.close()
        self.vehicle.close()


def run_sitl(cfg: SitlConfig) -> dict:
    sitl = Sitl(cfg)
    try:
        return sitl.run()
    finally:
        sitl.close()

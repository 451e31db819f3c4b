"""``aquashield run``: the onboard daemon. MAVLink in, filtered state, ONNX policy, shield, motors out.

One control cycle every 0.1 s (or, with ``lockstep``, one per TIMESYNC request of a
lock-step SITL, answered after the cycle's motor command):

1. take the packets that arrived: sensor readings go to the Kalman filter and the lidar
   buffer, targets and vehicle state are updated;
2. check health: GPS, compass and lidar younger than their limits, the vehicle's heartbeat
   alive, the filter initialised, no missed-deadline streak. Unhealthy: motors to zero
   (trim PWM), HOLD requested once, reason logged; control resumes (MANUAL requested) only
   after ``resume_after`` healthy cycles;
3. build the observation with the contract's own code (``aquashield.core.contract``) from the
   filtered pose, the target and the latest lidar scan; its uncertainty box from the
   filter's covariance;
4. run the policy; let the shield replace a forbidden action. A new target more than
   ``leg_brake_angle_deg`` off the bow is preceded by the leg brake
   (:class:`~aquashield.core.contract.LegBrake`, as ArduPilot Rover stops before a pivot turn):
   both motors astern until the filtered forward speed is down to
   ``leg_brake_stop_speed_mps``, the policy idle meanwhile;
5. send RC_CHANNELS_OVERRIDE (RC1 left, RC3 right paddle; PWM table in the config) and
   write the decision-log line.

Targets come from ``--mission`` (TOML/JSON list of lat/lon), else from the vehicle's
mission (downloaded with the mission protocol; item 0 is home), and are replaced live by
DO_REPOSITION or SET_POSITION_TARGET_GLOBAL_INT. A reached target is reported with
MISSION_ITEM_REACHED and resets the policy's recurrent state.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from aquashield.core.config import bounded
from aquashield.core.config import load as load_config
from aquashield.core.contract import (
    BRAKE_POWERS,
    N_OBS,
    N_RAYS,
    LegBrake,
    build_observation,
    power_to_pwm,
    target_geometry,
)
from aquashield.core.files import write_atomic
from aquashield.core.geodesy import geodetic_to_ned
from aquashield.core.mavlink import load_signing_key, mavlink, whole_number
from aquashield.runtime.control import ControlStep, Source
from aquashield.runtime.estimator import EstimatorConfig, StateEstimator, observation_box
from aquashield.runtime.guard import ContinuousRepair, Repair, ShieldGuard
from aquashield.runtime.link import RuntimeLink
from aquashield.runtime.lookahead import GroundVelocity, Lookahead, LookaheadConfig, PoseSmoother, Vehicle
from aquashield.runtime.policy import Policy

MANUAL, HOLD = 0, 4


def rss_mb(pid: int | str = "self") -> float:
    """A process's resident memory in MB (Linux /proc; NaN elsewhere or once it has gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


@dataclass(frozen=True)
class RuntimeConfig:
    """Daemon settings; ``--config FILE`` (TOML or JSON, keys as below) overrides the defaults."""

    sysid: int = bounded(245, ge=1, le=255)
    """This computer's MAVLink system id; the vehicle's MAV_GCS_SYSID must equal it."""
    vehicle_sysid: int = bounded(1, ge=1, le=255)
    """The autopilot's system id."""
    gcs_sysids: tuple[int, ...] = bounded((255,), ge=1, le=255)
    """Ground stations whose target commands are accepted."""
    period_s: float = bounded(0.1, gt=0.0, le=10.0)
    """Control period (10 Hz)."""
    deadline_s: float = bounded(0.1, gt=0.0, le=10.0)
    """A cycle longer than this is a missed deadline."""
    miss_streak: int = bounded(3, ge=1)
    """Consecutive missed deadlines that trigger the failsafe."""
    gps_max_age_s: float = bounded(1.0, gt=0.0)
    compass_max_age_s: float = bounded(0.5, gt=0.0)
    lidar_max_age_s: float = bounded(0.5, gt=0.0)
    heartbeat_timeout_s: float = bounded(3.0, gt=0.0)
    resume_after: int = bounded(5, ge=0)
    """Healthy cycles before control resumes after a failsafe."""
    target_radius_m: float = bounded(1.0, gt=0.0)
    """A target counts as reached within this distance of the filtered position."""
    pwm_min: int = bounded(1100, ge=800, le=2200)
    pwm_trim: int = bounded(1500, ge=800, le=2200)
    pwm_max: int = bounded(1900, ge=800, le=2200)
    """Motor power -1 / 0 / +1 maps to these PWM values on RC1 (left) and RC3 (right)."""
    lidar_range_m: float | None = bounded(None, gt=0.0)
    """Lidar normaliser; None = the policy's metadata (``aquashield.observation``), else 10 m."""
    distance_max_m: float | None = bounded(None, gt=0.0)
    """Target distance normaliser; None = the policy's metadata, else 70.7 m (50 m arena diagonal)."""
    lidar_halfwidth: float = bounded(0.0, ge=0.0, le=1.0)
    """Uncertainty of each normalised lidar entry in the shield's box."""
    shield_repair: Repair = Repair.NEAREST
    """How the shield replaces a discrete policy's forbidden action (:class:`aquashield.runtime.guard.Repair`):
    ``nearest`` the allowed action of nearest motor command, ``best-q`` the one of highest Q."""
    shield_repair_continuous: ContinuousRepair = ContinuousRepair.AHEAD
    """How the shield replaces a continuous policy's forbidden command
    (:class:`aquashield.runtime.guard.ContinuousRepair`): ``ahead`` the nearest obeying command moved ahead
    to the policy's forward power, ``nearest`` the nearest obeying command alone."""
    leg_brake_angle_deg: float = bounded(60.0, ge=0.0, le=180.0)
    """Brake before a new target more than this far off the bow (degrees; 180 = never): both
    motors astern until the forward speed is down to ``leg_brake_stop_speed_mps`` or
    ``leg_brake_max_s`` has passed (:class:`aquashield.core.contract.LegBrake`; ArduPilot Rover's
    ``WP_PIVOT_ANGLE`` has the same default)."""
    leg_brake_stop_speed_mps: float = bounded(0.3, ge=0.0)
    leg_brake_max_s: float = bounded(3.0, ge=0.0)
    check_pairing: bool = True
    """Read MAV_GCS_SYSID at start-up and refuse to drive when it is not ``sysid``."""
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    lookahead: LookaheadConfig = field(default_factory=LookaheadConfig)
    """The shield's lookahead layer (:class:`aquashield.runtime.lookahead.LookaheadConfig`); it
    flies with the shield's index (``--shield``) or alone (``--lookahead``), and ``enabled =
    false`` leaves the properties alone."""

    def __post_init__(self) -> None:
        if not self.pwm_min < self.pwm_trim < self.pwm_max:
            raise ValueError(f"the PWM table pwm_min = {self.pwm_min} < pwm_trim = {self.pwm_trim} < "
                             f"pwm_max = {self.pwm_max} must increase")

    @staticmethod
    def load(path: str | Path | None, **overrides) -> RuntimeConfig:
        """The settings of the TOML/JSON file ``path`` (None: the defaults), with ``overrides``
        (keyword = value; None leaves a key alone); ConfigError naming a bad key."""
        return load_config(RuntimeConfig, path, "runtime config", overrides=overrides)

    def leg_brake(self) -> LegBrake:
        """The leg brake these settings describe."""
        return LegBrake(self.leg_brake_angle_deg, self.leg_brake_stop_speed_mps, self.leg_brake_max_s)


@dataclass(frozen=True)
class Mission:
    """A mission file: ``targets = [[lat_deg, lon_deg], ...]`` (TOML, or JSON with the same key)."""

    targets: tuple[tuple[float, float], ...]
    """WGS-84 latitude and longitude of each target, degrees, in the order they are sailed."""

    def __post_init__(self) -> None:
        if not self.targets:
            raise ValueError("targets = [] needs at least one [lat_deg, lon_deg] entry")
        for i, (lat, lon) in enumerate(self.targets):
            if not (abs(lat) <= 90 and abs(lon) <= 180):
                raise ValueError(f"targets[{i}] = [{lat!r}, {lon!r}] is not [lat_deg, lon_deg] (|lat| <= 90, "
                                 "|lon| <= 180)")


def load_mission(path: str | Path) -> list[tuple[float, float]]:
    """The targets of a mission file (:class:`Mission`); ConfigError naming a bad entry."""
    return list(load_config(Mission, path, "mission").targets)


@dataclass
class Stats:
    cycles: int = 0
    control_cycles: int = 0
    failsafe_cycles: int = 0
    interventions: int = 0
    deadline_misses: int = 0
    targets_reached: int = 0
    leg_brakes: int = 0
    """New targets that the leg brake stopped for."""
    brake_cycles: int = 0
    """Cycles spent braking (no policy decision in them)."""
    failsafe_events: list = field(default_factory=list)
    layers: dict = field(default_factory=dict)
    """The shield's interventions by layer (properties, lookahead, stop)."""
    coverage: dict = field(default_factory=dict)
    """Shielded control cycles by the certificate's coverage of their uncertainty box
    (:class:`aquashield.runtime.guard.Coverage`: outside, proven, open)."""
    latency_ms: list = field(default_factory=list)
    """Per control cycle: (total, filter, policy, shield, io) in ms."""


def _finite_or_none(v: float) -> float | None:
    return round(v, 3) if math.isfinite(v) else None


class DecisionLog:
    """JSON lines, flushed at least once a second (a crash loses at most the last second)."""

    def __init__(self, path: Path | None):
        self._f = open(path, "a", encoding="utf-8") if path is not None else None  # noqa: SIM115
        self._flushed = time.monotonic()

    def write(self, record: dict) -> None:
        if self._f is None:
            return
        self._f.write(json.dumps(record, separators=(",", ":")) + "\n")
        now = time.monotonic()
        if now - self._flushed >= 1.0:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._flushed = now

    def close(self) -> None:
        if self._f is not None:
            self._f.flush()
            self._f.close()


@dataclass
class MissionDownload:
    """A download of the vehicle's mission in progress (the mission protocol, item 0 = home)."""

    count: int = 0
    """Items the vehicle announced (MISSION_COUNT); 0 until it has."""
    items: dict = field(default_factory=dict)
    """MISSION_ITEM_INT messages received, by sequence number."""
    asked_s: float = -math.inf
    """When the last request went out (the daemon's clock), for the retry."""

    def missing(self) -> list[int]:
        return [seq for seq in range(self.count) if seq not in self.items]


@dataclass
class VehicleLink:
    """What the daemon knows of the vehicle at the other end of the link."""

    t_heartbeat: float = -math.inf
    """When its last HEARTBEAT arrived (-inf: none yet)."""
    mode: int | None = None
    """Its custom mode (ArduPilot Rover's mode number), from the heartbeat."""
    armed: bool = False
    paired: bool | None = None
    """Whether its MAV_GCS_SYSID is this daemon's system id (None: not known yet)."""
    origin: tuple[float, float] | None = None
    """(lat_deg, lon_deg) of the local NED frame: the vehicle's home, else the first GPS fix."""


@dataclass
class SensorClock:
    """When each sensor last gave a valid reading (the daemon's clock; -inf: never)."""

    gps: float = -math.inf
    compass: float = -math.inf
    lidar: float = -math.inf
    arrival_wall_s: float = 0.0
    """perf_counter() of the latest GPS or lidar packet: where a cycle's latency starts."""


class Daemon:
    def __init__(self, mavlink_url: str, policy: str | Path, shield: str | Path | None, cfg: RuntimeConfig,
                 mission: str | Path | None = None, signing_key: str | Path | None = None,
                 log_dir: str | Path | None = None, lockstep: bool = False, lookahead: bool = False):
        from aquashield.core.index import load_index

        self.mission_file = load_mission(mission) if mission is not None else None  # refused before any I/O
        self.cfg = cfg
        self.leg_brake = cfg.leg_brake()
        self.policy = Policy(policy)
        meta = self.policy.observation_meta
        self.lidar_range = cfg.lidar_range_m or float(meta.get("lidar_range_m", 10.0))
        self.distance_max = cfg.distance_max_m or float(meta.get("distance_max_m", 50.0 * math.sqrt(2)))
        self.guard = None
        if shield is not None:
            index = load_index(shield, self.policy.sha256)
            self.guard = ShieldGuard.for_policy(index, self.policy, cfg.shield_repair, cfg.shield_repair_continuous)
        key = load_signing_key(signing_key) if signing_key is not None else None
        self.log_dir = Path(log_dir) if log_dir is not None else None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.link = RuntimeLink(mavlink_url, cfg.sysid, cfg.vehicle_sysid, cfg.gcs_sysids, key,
                                self.log_dir / "runtime.tlog" if self.log_dir else None, self.lidar_range)
        self.decisions = DecisionLog(self.log_dir / "decisions.jsonl" if self.log_dir else None)
        self.lockstep = lockstep
        self.est = StateEstimator(cfg.estimator)
        self.stats = Stats()
        self.targets: list[tuple[int, float, float]] = []  # (seq, lat, lon)
        self.target_i = 0
        shielded = self.guard is not None or lookahead  # the lookahead flies with the index, or alone when asked
        look = Lookahead(cfg.lookahead) if shielded and cfg.lookahead.enabled else None
        self.control = ControlStep(self.policy, self.guard, self.leg_brake, look)
        self._smooth = PoseSmoother(cfg.lookahead.pose_time_s)
        self._track = GroundVelocity()
        self._leg: tuple[int, float, float] | None = None  # the target whose leg the control step has judged
        self.vehicle = VehicleLink(paired=None if cfg.check_pairing else True)
        self.seen = SensorClock()
        self.lidar: np.ndarray | None = None
        self.failsafe_reason: str | None = "starting"
        self._healthy_run = 0
        self._hold_requested = False
        self._miss_run = 0
        self._stop = False
        self._sim_t = 0.0
        self._pending_sync = None
        self._backlog: list = []
        self._mission_dl: MissionDownload | None = None
        self._obs = np.zeros((1, N_OBS), np.float32)
        self._dist, self._bear = np.zeros(1), np.zeros(1)
        if self.mission_file is not None:
            self.targets = [(i, lat, lon) for i, (lat, lon) in enumerate(self.mission_file)]
        self._handlers = {  # message type -> (handler, whether only the vehicle's autopilot may send it)
            "TIMESYNC": (self._on_timesync, True),
            "HEARTBEAT": (self._on_heartbeat, True),
            "HOME_POSITION": (self._on_home, True),
            "GPS_RAW_INT": (self._on_gps, True),
            "SCALED_IMU": (self._on_compass, True),
            "OBSTACLE_DISTANCE": (self._on_lidar, True),
            "PARAM_VALUE": (self._on_param_value, True),
            "COMMAND_LONG": (self._on_command, False),
            "COMMAND_INT": (self._on_command, False),
            "SET_POSITION_TARGET_GLOBAL_INT": (self._on_position_target, False),
            "MISSION_COUNT": (self._on_mission_count, True),
            "MISSION_ITEM_INT": (self._on_mission_item, True),
        }

    @property
    def origin(self) -> tuple[float, float] | None:
        return self.vehicle.origin

    @property
    def paired(self) -> bool | None:
        return self.vehicle.paired

    # ------------------------------------------------------------------ clock
    def now(self) -> float:
        return self._sim_t if self.lockstep else time.monotonic()

    def log(self, text: str) -> None:
        print(f"runtime: {text}", flush=True)

    def stop(self, *_args) -> None:
        self._stop = True

    # --------------------------------------------------------------- messages
    def _to_local(self, lat: float, lon: float) -> tuple[float, float]:
        return geodetic_to_ned(lat, lon, *self.origin)

    def handle(self, m) -> None:
        """Acts on one message that the link accepted (its source is the vehicle or a ground station)."""
        entry = self._handlers.get(m.get_type())
        if entry is None:
            return
        handler, vehicle_only = entry
        if vehicle_only and not self.link.from_vehicle(m):
            return
        handler(m, self.now())

    def _on_timesync(self, m, t: float) -> None:
        if m.tc1 == 0:  # the vehicle's lock-step clock: one cycle per request
            self._pending_sync = m
            self._sim_t = m.ts1 * 1e-9

    def _on_heartbeat(self, m, t: float) -> None:
        v = self.vehicle
        first = v.t_heartbeat == -math.inf
        v.t_heartbeat = t
        if first:  # the vehicle is there: ask for the pairing parameter and the mission at once
            self._on_vehicle_found()
        v.mode = m.custom_mode
        v.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _on_home(self, m, t: float) -> None:
        if self.vehicle.origin is None:
            self.vehicle.origin = (m.latitude * 1e-7, m.longitude * 1e-7)

    def _on_gps(self, m, t: float) -> None:
        fix = self.link.gps(m)
        if fix is None:
            return
        if self.vehicle.origin is None:
            self.vehicle.origin = (fix.lat_deg, fix.lon_deg)
        self.est.update_gps(t, *self._to_local(fix.lat_deg, fix.lon_deg))
        self.seen.gps = t
        self.seen.arrival_wall_s = time.perf_counter()

    def _on_compass(self, m, t: float) -> None:
        c = self.link.compass(m)
        if c is not None:
            self.est.update_compass(t, c.heading_rad)
            self.seen.compass = t

    def _on_lidar(self, m, t: float) -> None:
        scan = self.link.lidar(m)
        if scan is not None:
            self.lidar = scan.ranges_m
            self.seen.lidar = t
            self.seen.arrival_wall_s = time.perf_counter()

    def _on_param_value(self, m, t: float) -> None:
        if m.param_id != "MAV_GCS_SYSID":
            return
        gcs_sysid = whole_number(m.param_value, 1, 255)
        if gcs_sysid is None:
            self.link.counters.invalid_reading += 1
            self.vehicle.paired = False
            self.log(f"refusing to drive: the vehicle reports MAV_GCS_SYSID = {m.param_value:g}, which is not "
                     f"a system id (1-255); set MAV_GCS_SYSID={self.cfg.sysid} on the vehicle")
            return
        self.vehicle.paired = gcs_sysid == self.cfg.sysid
        if not self.vehicle.paired:
            self.log(f"refusing to drive: the vehicle's MAV_GCS_SYSID is {gcs_sysid}, this daemon's "
                     f"system id is {self.cfg.sysid}; set MAV_GCS_SYSID={self.cfg.sysid} on the vehicle "
                     f"(or start with --sysid {gcs_sysid})")

    def _on_command(self, m, t: float) -> None:
        if m.command != mavlink.MAV_CMD_DO_REPOSITION:
            return
        lat, lon = (m.x * 1e-7, m.y * 1e-7) if m.get_type() == "COMMAND_INT" else (m.param5, m.param6)
        self._live_target(lat, lon)

    def _on_position_target(self, m, t: float) -> None:
        self._live_target(m.lat_int * 1e-7, m.lon_int * 1e-7)

    def _on_mission_count(self, m, t: float) -> None:
        if self._mission_dl is not None:
            self._mission_dl.count, self._mission_dl.items = m.count, {}
            self._request_next_item()

    def _on_mission_item(self, m, t: float) -> None:
        if self._mission_dl is not None:
            self._mission_dl.items[m.seq] = m
            self._request_next_item()

    def _on_vehicle_found(self) -> None:
        if self.cfg.check_pairing and self.vehicle.paired is None:
            self._request_pairing()
        if not self.targets and self._mission_dl is None and self.mission_file is None:
            self._mission_dl = MissionDownload()
            self._request_mission_list()

    def _request_pairing(self) -> None:
        self.link.send(self.link.mav.param_request_read_encode(self.cfg.vehicle_sysid, 1, b"MAV_GCS_SYSID", -1))

    def _request_mission_list(self) -> None:
        self._mission_dl.asked_s = self.now()
        self.link.send(self.link.mav.mission_request_list_encode(self.cfg.vehicle_sysid, 1, 0))

    def _live_target(self, lat: float, lon: float) -> None:
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
            self.link.counters.invalid_reading += 1
            return
        self.targets = [(-1, lat, lon)]
        self.target_i = 0
        self.log(f"live target {lat:.7f}, {lon:.7f}")

    def _request_next_item(self) -> None:
        dl = self._mission_dl
        missing = dl.missing()
        if missing:
            self.link.send(self.link.mav.mission_request_int_encode(self.cfg.vehicle_sysid, 1, missing[0], 0))
            dl.asked_s = self.now()
            return
        self.link.send(self.link.mav.mission_ack_encode(self.cfg.vehicle_sysid, 1, mavlink.MAV_MISSION_ACCEPTED, 0))
        items = [dl.items[seq] for seq in range(dl.count)]
        self.targets = [(m.seq, m.x * 1e-7, m.y * 1e-7) for m in items[1:]
                        if m.command == mavlink.MAV_CMD_NAV_WAYPOINT]
        self.target_i = 0
        self._mission_dl = None
        self.log(f"vehicle mission: {len(self.targets)} targets")

    # ----------------------------------------------------------------- health
    def _health(self, t: float) -> str | None:
        c = self.cfg
        hb = self.vehicle.t_heartbeat
        if t - hb > c.heartbeat_timeout_s:
            return "no vehicle heartbeat yet" if hb == -math.inf else "vehicle heartbeat lost"
        if t - self.seen.gps > c.gps_max_age_s:
            return "GPS stale or invalid"
        if t - self.seen.compass > c.compass_max_age_s:
            return "compass stale or invalid"
        if t - self.seen.lidar > c.lidar_max_age_s:
            return "lidar stale or invalid"
        if not self.est.ready:
            return "state estimate not initialised"
        if not np.isfinite(self.est.x).all():
            return "state estimate not finite"
        if self._miss_run >= c.miss_streak:
            return f"{self._miss_run} missed deadlines in a row"
        return None

    # ----------------------------------------------------------------- output
    def _send_motors(self, motors: np.ndarray) -> None:
        c = self.cfg
        left, right = (power_to_pwm(float(m), c.pwm_min, c.pwm_trim, c.pwm_max) for m in motors[:2])
        self.link.send(self.link.mav.rc_channels_override_encode(self.cfg.vehicle_sysid, 1, left, 65535, right,
                                                                 *([65535] * 5)))

    def _request_mode(self, mode: int) -> None:
        self.link.send(self.link.mav.command_long_encode(self.cfg.vehicle_sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                         mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode,
                                                         0, 0, 0, 0, 0))

    # ------------------------------------------------------------------ cycle
    def cycle(self) -> dict:
        """One control cycle; returns the decision-log record."""
        t0 = time.perf_counter()
        t = self.now()
        self.stats.cycles += 1
        record: dict = {"t": round(t, 3)}
        if not self._healthy(t, record):
            return self._log(record, np.zeros(2))
        self.est.predict(t)
        x = self.est.x
        t1 = time.perf_counter()
        target = self._current_target(x, record)
        if target is None:
            return self._log(record, np.zeros(2))
        seq, tn, te = target
        d, b = target_geometry(np.array([x[0]]), np.array([x[1]]), np.array([x[3]]), np.array([tn]),
                               np.array([te]), out=(self._dist, self._bear))
        obs = build_observation(self.lidar[None, :N_RAYS], self.lidar_range, d, b, self.distance_max,
                                out=self._obs)[0]
        self._judge_leg(self.targets[self.target_i], float(b[0]), float(x[2]))
        t2 = time.perf_counter()
        vehicle = None
        if self.control.lookahead is not None:
            hull, (ml, mr) = self.control.lookahead.hull, self.control.last_motors
            u, psi = float(x[2]), float(x[3])
            c, s = math.cos(psi), math.sin(psi)
            track = self._track(t, float(x[0]), float(x[1]))
            v = 0.0 if track is None else -track[0] * s + track[1] * c  # sideways, from the track
            n, e = self._smooth(t, float(x[0]), float(x[1]), u * c - v * s, u * s + v * c)
            state = (n, e, psi, u, v, float(x[4]), hull.prop_command(float(ml)), hull.prop_command(float(mr)))
            vehicle = Vehicle(t, state, self.lidar[:N_RAYS], self.lidar_range)
        cmd = self.control(obs, float(x[2]), lambda: observation_box(obs, self.est, (tn, te), self.distance_max,
                                                                      self.cfg.lidar_halfwidth), vehicle)
        pos = [round(float(x[0]), 2), round(float(x[1]), 2)]
        if cmd.braking:
            self.stats.brake_cycles += 1
            record.update(state="brake", target=seq, pos=pos, speed=round(float(x[2]), 3), motors=list(BRAKE_POWERS))
            return self._log(record, cmd.motors)
        if cmd.replaced:
            self.stats.interventions += 1
            self.stats.layers[cmd.source.value] = self.stats.layers.get(cmd.source.value, 0) + 1
            self.log(f"shield ({cmd.source.value}): {self._reason(cmd)}")
        if cmd.verdict is not None:
            cover = cmd.verdict.coverage.value
            self.stats.coverage[cover] = self.stats.coverage.get(cover, 0) + 1
        t4 = time.perf_counter()
        self._send_motors(cmd.motors)
        t5 = time.perf_counter()
        arrival = min(self.seen.arrival_wall_s, t0) if self.seen.arrival_wall_s else t0
        total = (t5 - arrival) * 1e3
        policy_s, shield_s = self.control.timing_s
        self.stats.latency_ms.append((total, (t2 - t0) * 1e3, policy_s * 1e3, shield_s * 1e3,
                                      ((t1 - t0) + (t5 - t4)) * 1e3))
        self.stats.control_cycles += 1
        verdict = cmd.verdict
        record.update(state="control", target=seq, pos=pos, obs=[round(float(v), 4) for v in obs],
                      action=cmd.action if self.policy.discrete else None,
                      motors=[round(float(v), 4) for v in cmd.motors],
                      layer=cmd.source.value,
                      shield=None if verdict is None else {"in_force": verdict.in_force, "replaced": verdict.replaced,
                                                           "coverage": verdict.coverage.value},
                      lookahead=None if cmd.look is None else {
                          "clear": cmd.look.clear, "clearance_m": _finite_or_none(cmd.look.clearance_m),
                          "unknown": cmd.look.unknown},
                      latency_ms=round(total, 3))
        self.decisions.write(record)
        return record

    @staticmethod
    def _reason(cmd) -> str:
        if cmd.source is Source.PROPERTIES or (cmd.source is Source.STOP and cmd.verdict is not None
                                                and cmd.verdict.blocked):
            return cmd.verdict.reason
        look = cmd.look
        why = "into water not seen free" if look.unknown else f"closer than the margin at {look.contact_s:.1f} s"
        return (f"motors {np.round(cmd.decision.motors, 3).tolist()} would take the hull {why}; "
                f"took {np.round(cmd.motors, 3).tolist()}")

    def _log(self, record: dict, motors: np.ndarray) -> dict:
        """Sends ``motors`` and writes ``record``: the end of a cycle that took no policy decision."""
        self._send_motors(motors)
        self.decisions.write(record)
        return record

    def _healthy(self, t: float, record: dict) -> bool:
        """Whether this cycle may drive; otherwise it holds the failsafe (HOLD requested once,
        motors to zero) or waits out ``resume_after`` healthy cycles, and says so in ``record``."""
        reason = self._health(t)
        if reason is None and self.vehicle.paired is False:
            reason = "not paired (MAV_GCS_SYSID)"
        if reason is None and self.vehicle.origin is None:
            reason = "no position origin"
        if reason is not None:
            self._healthy_run = 0
            if reason != self.failsafe_reason:
                self.log(f"failsafe: {reason}; motors to zero, HOLD requested")
                self.stats.failsafe_events.append({"t": round(t, 3), "reason": reason})
                self.failsafe_reason = reason
            if not self._hold_requested and self.vehicle.mode is not None and self.vehicle.mode != HOLD:
                self._request_mode(HOLD)
                self._hold_requested = True
            self.stats.failsafe_cycles += 1
            record.update(state="failsafe", reason=reason)
            return False
        if self.failsafe_reason is not None:
            self._healthy_run += 1
            if self._healthy_run < self.cfg.resume_after:
                record.update(state="recovering", reason=self.failsafe_reason)
                return False
            self.log(f"inputs healthy again after '{self.failsafe_reason}'; resuming control")
            self.failsafe_reason = None
            self._hold_requested = False
            if self.vehicle.mode != MANUAL:
                self._request_mode(MANUAL)
        return True

    def _current_target(self, x: np.ndarray, record: dict) -> tuple[int, float, float] | None:
        """(seq, north, east) of the target to sail to, after counting one reached; None (and the
        record's state) when the mission is idle or done."""
        if self.target_i >= len(self.targets):
            record.update(state="idle")
            return None
        seq, lat, lon = self.targets[self.target_i]
        tn, te = self._to_local(lat, lon)
        if math.hypot(tn - x[0], te - x[1]) > self.cfg.target_radius_m:
            return seq, tn, te
        self.log(f"target {seq} reached")
        if seq >= 0:
            self.link.send(self.link.mav.mission_item_reached_encode(seq))
        self.stats.targets_reached += 1
        self.target_i += 1
        if self.target_i >= len(self.targets):
            record.update(state="done", reached=seq)
            return None
        seq, lat, lon = self.targets[self.target_i]
        return (seq, *self._to_local(lat, lon))

    def _judge_leg(self, target: tuple[int, float, float], bearing_rad: float, speed_mps: float) -> None:
        """A new target (judged once): the control step resets the policy's state and judges the leg brake."""
        if target == self._leg:
            return
        self._leg = target
        self.control.new_target(bearing_rad)
        if self.control.braking(speed_mps):
            self.stats.leg_brakes += 1
            self.log(f"leg brake for target {target[0]}: {math.degrees(bearing_rad):+.0f} deg off the bow "
                     f"at {speed_mps:.1f} m/s")

    # ------------------------------------------------------------------- loop
    def _housekeeping(self, now: float, state: dict) -> None:
        """Once a second (on the vehicle's clock in lock-step): heartbeat, log flush, retries."""
        if now - state["hb"] >= 1.0:
            state["hb"] = now
            if self.link.tlog is not None:
                self.link.tlog.flush()  # like the decision log: a crash loses at most the last second
            self.link.send(self.link.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                          mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                          mavlink.MAV_STATE_ACTIVE))
            if self.cfg.check_pairing and self.vehicle.paired is None:
                self._request_pairing()
            if self._mission_dl is not None and now - self._mission_dl.asked_s > 2.0:
                if self._mission_dl.count:
                    self._request_next_item()
                else:
                    self._request_mission_list()

    def run(self, duration_s: float | None = None, max_cycles: int | None = None, exit_when_done: bool = False
            ) -> dict:
        """Runs until SIGINT/SIGTERM, ``duration_s`` wall seconds, ``max_cycles`` cycles, or (with
        ``exit_when_done``) the last target reached."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):
                signal.signal(sig, self.stop)
        import select

        # The first loop iteration's housekeeping sends the first heartbeat.
        start = time.monotonic()
        state = {"hb": -math.inf}
        next_cycle = time.monotonic()
        try:
            while not self._stop:
                wall = time.monotonic()
                if duration_s is not None and wall - start >= duration_s:
                    break
                if max_cycles is not None and self.stats.cycles >= max_cycles:
                    break
                if exit_when_done and self.all_done:
                    break
                timeout = 0.05 if self.lockstep else max(0.0, min(0.05, next_cycle - wall))
                fd = self.link.fd
                if fd is not None and timeout > 0:
                    with contextlib.suppress(OSError, ValueError):
                        select.select([fd], [], [], timeout)
                queue, self._backlog = self._backlog + self.link.read(), []
                for i, m in enumerate(queue):
                    self.handle(m)
                    if self.lockstep and self._pending_sync is not None:
                        self._backlog = queue[i + 1:]  # the frame's data is in: its cycle runs first
                        break
                # Lock-step: the vehicle's clock times heartbeats and retries, so a run is reproducible.
                self._housekeeping(self.now(), state)
                if self.lockstep:
                    if self._pending_sync is not None:
                        self._run_cycle()
                        sync, self._pending_sync = self._pending_sync, None
                        self.link.send(self.link.mav.timesync_encode(max(1, time.monotonic_ns()), sync.ts1))
                elif time.monotonic() >= next_cycle:
                    self._run_cycle()
                    next_cycle += self.cfg.period_s
                    if time.monotonic() > next_cycle:  # fell behind: do not burst
                        next_cycle = time.monotonic() + self.cfg.period_s
        finally:
            self._send_motors(np.zeros(2))
            self.decisions.close()
            if self.link.tlog is not None:
                self.link.tlog.flush()
        return self.summary()

    @property
    def all_done(self) -> bool:
        return bool(self.targets) and self.target_i >= len(self.targets)

    def _run_cycle(self) -> None:
        c0 = time.perf_counter()
        self.cycle()
        dt = time.perf_counter() - c0
        if dt > self.cfg.deadline_s:
            self.stats.deadline_misses += 1
            self._miss_run += 1
            self.log(f"missed the {self.cfg.deadline_s * 1e3:.0f} ms deadline: cycle took {dt * 1e3:.1f} ms")
        else:
            self._miss_run = 0

    def summary(self) -> dict:
        lat = np.asarray(self.stats.latency_ms) if self.stats.latency_ms else np.zeros((0, 5))
        pct = {}
        if len(lat):
            for i, name in enumerate(("total", "filter", "policy", "shield", "io")):
                pct[name] = {"p50": float(np.percentile(lat[:, i], 50)), "p99": float(np.percentile(lat[:, i], 99)),
                             "max": float(lat[:, i].max())}
        s = asdict(self.stats)
        s.pop("latency_ms")
        s.update(latency_ms=pct, link=self.link.counters.as_dict(), targets=len(self.targets),
                 rejected_gps=self.est.rejected_gps, rejected_compass=self.est.rejected_compass,
                 rss_mb=rss_mb(), torch_imported="torch" in sys.modules, origin=self.origin,
                 reached=[seq for seq, _, _ in self.targets[:self.target_i]])
        return s

    def close(self) -> None:
        self.link.close()


def run_daemon(mavlink_url: str, policy: str, shield: str | None, cfg: RuntimeConfig, **kw) -> dict:
    run_kw = {k: kw.pop(k, None) for k in ("duration_s", "max_cycles")}
    run_kw["exit_when_done"] = bool(kw.pop("exit_when_done", False))
    d = Daemon(mavlink_url, policy, shield, cfg, **kw)
    try:
        s = d.run(**run_kw)
    finally:
        d.close()
    print("runtime: summary " + json.dumps(s), flush=True)
    if d.log_dir is not None:
        write_atomic(d.log_dir / "summary.json", json.dumps(s, indent=1))
    return s


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `aquashield run`")

"""Scenarios: arena, obstacles, start poses, targets, sea state and sensors, as TOML data.

A scenario file maps one to one onto the frozen dataclasses below; every field has a
unit in its name and a docstring. :func:`load_scenario` validates the whole file and
reports the first bad key or value with the file name and the fix. Shipped scenarios
live in ``sim_fmu/scenarios/`` and are loaded by name (``"training"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum
from functools import cached_property
from pathlib import Path

import numpy as np

from aquashield.core import config

SCENARIO_DIR = Path(__file__).parent / "scenarios"


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the file, the key and the fix."""


class StartMode(Enum):
    RANDOM = "random"
    """Uniform obstacle-free position with ``clearance_m``, uniform heading."""
    FIXED = "fixed"
    """Cycle through ``poses``."""


class TargetMode(Enum):
    RANDOM = "random"
    """Uniform obstacle-free point, at least ``min_distance_m`` from the boat."""
    SEQUENCE = "sequence"
    """The hand-designed ``points``, in order (evaluation scenarios)."""


@dataclass(frozen=True)
class Arena:
    north_min_m: float = -25.0
    """Southern boundary."""
    north_max_m: float = 25.0
    """Northern boundary."""
    east_min_m: float = -25.0
    """Western boundary."""
    east_max_m: float = 25.0
    """Eastern boundary."""

    @property
    def diagonal_m(self) -> float:
        return math.hypot(self.north_max_m - self.north_min_m, self.east_max_m - self.east_min_m)


@dataclass(frozen=True)
class Circle:
    north_m: float
    """Centre, North."""
    east_m: float
    """Centre, East."""
    radius_m: float
    """Radius."""


@dataclass(frozen=True)
class Box:
    north_m: float
    """Centre, North."""
    east_m: float
    """Centre, East."""
    half_length_m: float
    """Half extent along the box's axis."""
    half_width_m: float
    """Half extent across the box's axis."""
    angle_deg: float = 0.0
    """Direction of the box's axis, clockwise from North."""


@dataclass(frozen=True)
class RandomLayout:
    """A layout that changes from episode to episode (domain randomisation of the obstacles).

    The scenario's obstacle *pool* is its listed circles and boxes plus ``circles`` and
    ``boxes`` more drawn once, uniformly in the arena, from ``seed``. At every boat reset
    each obstacle of the pool is present with probability ``presence``, drawn from the
    episode's random stream; a boat that sails on after reaching a target keeps its
    layout. The defaults (nothing drawn, presence 1) are a fixed layout."""

    circles: int = 0
    """Circles drawn into the pool."""
    boxes: int = 0
    """Boxes drawn into the pool."""
    presence: float = 1.0
    """Probability that each obstacle of the pool is present in an episode."""
    circle_radius_m: tuple[float, float] = (1.0, 2.5)
    """Range of the drawn circles' radii."""
    box_half_length_m: tuple[float, float] = (1.0, 6.0)
    """Range of the drawn boxes' half lengths."""
    box_half_width_m: tuple[float, float] = (0.5, 1.5)
    """Range of the drawn boxes' half widths (their angle is uniform)."""
    seed: int = 0
    """Seed of the drawn pool (the pool is part of the scenario, the same in every run)."""

    def __post_init__(self) -> None:
        for key in ("circle_radius_m", "box_half_length_m", "box_half_width_m"):
            low, high = getattr(self, key)
            if not low <= high:
                raise ValueError(f"{key} = {[low, high]}: the low end must not exceed the high end")

    @property
    def varies(self) -> bool:
        return self.presence < 1.0


@dataclass(frozen=True)
class Start:
    mode: StartMode = StartMode.RANDOM
    """How start poses are chosen."""
    poses: tuple[tuple[float, float, float], ...] = ()
    """(north_m, east_m, heading_deg) for ``mode = "fixed"``."""
    clearance_m: float = 2.0
    """Least distance from the boat's centre to any obstacle or wall (random mode)."""


@dataclass(frozen=True)
class Targets:
    mode: TargetMode = TargetMode.RANDOM
    """How targets are chosen."""
    points: tuple[tuple[float, float], ...] = ()
    """(north_m, east_m) for ``mode = "sequence"``."""
    clearance_m: float = 1.5
    """Least distance from a random target to any obstacle or wall."""
    min_distance_m: float = 5.0
    """Least distance from the boat to a new random target."""
    max_distance_m: float = 40.0
    """Largest distance from the boat to a new random target."""
    radius_m: float = 1.0
    """The target is reached when the boat's centre is this close."""


@dataclass(frozen=True)
class Episode:
    time_limit_s: float = 60.0
    """Episodes are truncated after this much simulated time."""
    keep_pose_after_success: bool = True
    """After reaching a target the boat sails on to the next one (the paper's protocol)
    instead of being reset; after a collision or a time-out it is always reset."""
    collision_margin_m: float = 0.0
    """A collision counts once the hull's clearance falls to this many metres (0: at
    contact). A training margin: a policy that learns to keep it has that much room left
    for a current or a layout it has not seen. Evaluate with 0."""


@dataclass(frozen=True)
class Reward:
    distance_scale_per_m: float = 0.1
    """Dense reward per metre of progress, d(t-1) - d(t)."""
    reach: float = 1.0
    """Reward for reaching the target."""
    collision: float = -1.0
    """Reward for a collision."""


@dataclass(frozen=True)
class Sea:
    hs_m: float = 0.3
    """Initial significant wave height (0 = calm water)."""
    tp_s: float = 2.5
    """Peak period."""
    gamma: float = 3.3
    """JONSWAP peak enhancement."""
    direction_deg: float = 0.0
    """Mean direction the waves travel toward, clockwise from North."""
    spread: float = 4.0
    """Directional spreading exponent s of cos^(2s)."""
    hs_min_m: float = 0.2
    """Lower bound of the drifting significant height."""
    hs_max_m: float = 0.45
    """Upper bound of the drifting significant height."""
    direction_drift_deg: float = 30.0
    """Largest deviation of the mean direction from ``direction_deg``."""
    drift_time_s: float = 60.0
    """Correlation time of the drift; 0 keeps the sea stationary."""
    components: int = 12
    """Spectral components per boat."""


@dataclass(frozen=True)
class Current:
    speed_mps: float = 0.0
    """Uniform current speed."""
    direction_deg: float = 0.0
    """Direction the current flows toward, clockwise from North."""
    speed_spread_mps: float = 0.0
    """At every boat reset the speed is drawn uniformly in ``speed_mps`` +- this (not below 0)."""
    direction_spread_deg: float = 0.0
    """At every boat reset the direction is drawn uniformly in ``direction_deg`` +- this
    (180: any direction)."""


@dataclass(frozen=True)
class Sensors:
    lidar_range_m: float = 10.0
    """Lidar maximum range; the observation divides by it."""
    lidar_noise_m: float = 0.0
    """Lidar range noise (standard deviation)."""
    gps_noise_m: float = 0.5
    """GPS horizontal error per axis (standard deviation)."""
    gps_rate_hz: float = 5.0
    """GPS fix rate."""
    compass_noise_deg: float = 1.0
    """Compass noise (standard deviation)."""
    compass_bias_deg: float = 0.0
    """Compass bias."""
    origin_lat_deg: float = 45.4384
    """Latitude of the arena's NED origin."""
    origin_lon_deg: float = 10.6974
    """Longitude of the arena's NED origin."""


@dataclass(frozen=True)
class Faults:
    """Faults the SITL injects (``aquashield sitl``); the training environments ignore them."""

    packet_loss: float = 0.0
    """Probability that a MAVLink packet is dropped, in each direction."""
    delay_s: float = 0.0
    """Extra latency of every packet, in each direction (simulated time)."""
    jitter_s: float = 0.0
    """Uniform random extra latency in [0, jitter_s] on top of ``delay_s``."""
    gps_dropouts: tuple[tuple[float, float], ...] = ()
    """[start_s, end_s] windows of simulated time without a GPS fix."""
    lidar_dropouts: tuple[tuple[float, float], ...] = ()
    """[start_s, end_s] windows in which the lidar sends nothing."""
    gps_bias_north_m: float = 0.0
    """Constant GPS position error, north."""
    gps_bias_east_m: float = 0.0
    """Constant GPS position error, east."""
    lidar_bias_m: float = 0.0
    """Constant error added to every lidar range (clipped to [0, range])."""

    def validate(self, where: str) -> None:
        if not 0.0 <= self.packet_loss < 1.0:
            raise ScenarioError(f"{where}: faults.packet_loss = {self.packet_loss} must be in [0, 1)")
        if self.delay_s < 0 or self.jitter_s < 0:
            raise ScenarioError(f"{where}: faults.delay_s and faults.jitter_s must be >= 0")
        for key in ("gps_dropouts", "lidar_dropouts"):
            for a, b in getattr(self, key):
                if not 0 <= a < b:
                    raise ScenarioError(f"{where}: faults.{key} window [{a}, {b}] must have 0 <= start < end")


@dataclass(frozen=True)
class Scenario:
    name: str
    """Short name."""
    description: str = ""
    """What the scenario is for."""
    arena: Arena = field(default_factory=Arena)
    circles: tuple[Circle, ...] = ()
    """Circular obstacles."""
    boxes: tuple[Box, ...] = ()
    """Rotated-box obstacles."""
    start: Start = field(default_factory=Start)
    targets: Targets = field(default_factory=Targets)
    episode: Episode = field(default_factory=Episode)
    reward: Reward = field(default_factory=Reward)
    sea: Sea = field(default_factory=Sea)
    current: Current = field(default_factory=Current)
    sensors: Sensors = field(default_factory=Sensors)
    faults: Faults = field(default_factory=Faults)
    random_layout: RandomLayout = field(default_factory=RandomLayout)
    solver_step_s: float = 0.05
    """Internal integration step of the FMU."""
    distance_max_m: float | None = None
    """Normaliser of the target distance in the observation; None = arena diagonal."""

    @property
    def distance_normaliser_m(self) -> float:
        return self.distance_max_m if self.distance_max_m is not None else self.arena.diagonal_m

    def fmu_parameters(self) -> dict[str, float | int]:
        """The FMU parameter assignments that realise this scenario."""
        a, s, c, n = self.arena, self.sea, self.current, self.sensors
        p: dict[str, float | int] = {
            "arena.northMin": a.north_min_m, "arena.northMax": a.north_max_m,
            "arena.eastMin": a.east_min_m, "arena.eastMax": a.east_max_m,
            "lidar.maxRange": n.lidar_range_m, "lidar.noiseStd": n.lidar_noise_m,
            "gps.originLatitude": n.origin_lat_deg, "gps.originLongitude": n.origin_lon_deg,
            "gps.noiseStd": n.gps_noise_m, "gps.rate": n.gps_rate_hz,
            "compass.noiseStd": math.radians(n.compass_noise_deg),
            "compass.bias": math.radians(n.compass_bias_deg),
            "waves.Hs": s.hs_m, "waves.Tp": s.tp_s, "waves.gamma": s.gamma,
            "waves.direction": math.radians(s.direction_deg), "waves.spread": s.spread,
            "waves.HsMin": s.hs_min_m, "waves.HsMax": s.hs_max_m,
            "waves.directionDrift": math.radians(s.direction_drift_deg),
            "waves.driftTime": s.drift_time_s, "waves.components": s.components,
            "current.speed": c.speed_mps, "current.direction": math.radians(c.direction_deg),
            "current.speedSpread": c.speed_spread_mps,
            "current.directionSpread": math.radians(c.direction_spread_deg),
            "solver.step": self.solver_step_s,
            "nCircles": len(self.pool_circles), "nBoxes": len(self.pool_boxes),
        }
        for i, ob in enumerate(self.pool_circles):
            p |= {f"circle[{i}].north": ob.north_m, f"circle[{i}].east": ob.east_m,
                  f"circle[{i}].radius": ob.radius_m}
        for i, ob in enumerate(self.pool_boxes):
            p |= {f"box[{i}].north": ob.north_m, f"box[{i}].east": ob.east_m,
                  f"box[{i}].halfLength": ob.half_length_m, f"box[{i}].halfWidth": ob.half_width_m,
                  f"box[{i}].angle": math.radians(ob.angle_deg)}
        return p

    # -------------------------------------------------------------- obstacles
    @cached_property
    def _drawn_pool(self) -> tuple[tuple[Circle, ...], tuple[Box, ...]]:
        r, a = self.random_layout, self.arena
        rng = np.random.default_rng(r.seed)

        def centre() -> tuple[float, float]:
            return (float(rng.uniform(a.north_min_m, a.north_max_m)), float(rng.uniform(a.east_min_m, a.east_max_m)))

        circles = tuple(Circle(*centre(), float(rng.uniform(*r.circle_radius_m))) for _ in range(r.circles))
        boxes = tuple(Box(*centre(), float(rng.uniform(*r.box_half_length_m)), float(rng.uniform(*r.box_half_width_m)),
                          float(rng.uniform(0.0, 180.0))) for _ in range(r.boxes))
        return circles, boxes

    @property
    def pool_circles(self) -> tuple[Circle, ...]:
        """Every circle the FMU holds: the listed ones, then those of ``random_layout``."""
        return self.circles + self._drawn_pool[0]

    @property
    def pool_boxes(self) -> tuple[Box, ...]:
        """Every box the FMU holds: the listed ones, then those of ``random_layout``."""
        return self.boxes + self._drawn_pool[1]

    def draw_layout(self, rng: np.random.Generator) -> tuple[int, int]:
        """The obstacles present in one episode, as the FMU's (circleMask, boxMask): bit i
        set = pool obstacle i present. -1 (all) for a fixed layout, without drawing."""
        r = self.random_layout
        if not r.varies:
            return -1, -1
        present = rng.random(len(self.pool_circles) + len(self.pool_boxes)) < r.presence
        nc = len(self.pool_circles)
        return _mask(present[:nc]), _mask(present[nc:])

    def require_fixed_layout(self, what: str) -> None:
        """Refuses a layout that changes per episode where ``what`` flies one layout."""
        if self.random_layout.varies:
            raise ScenarioError(f"scenario {self.name!r} draws a new obstacle layout every episode "
                                f"(random_layout.presence = {self.random_layout.presence}); {what} flies one fixed "
                                "layout: use a scenario without [random_layout], e.g. 'test'")

    # -------------------------------------------------------------- geometry
    def point_clearance(self, north_m: np.ndarray, east_m: np.ndarray,
                        layout: tuple[int, int] = (-1, -1)) -> np.ndarray:
        """Distance from points to the nearest obstacle or wall (0 inside), vectorised;
        ``layout`` = (circleMask, boxMask) of :meth:`draw_layout` counts only the obstacles present."""
        n, e = np.asarray(north_m, float), np.asarray(east_m, float)
        a = self.arena
        d = np.minimum.reduce([n - a.north_min_m, a.north_max_m - n, e - a.east_min_m, a.east_max_m - e])
        for i, c in enumerate(self.pool_circles):
            if layout[0] >> i & 1:
                d = np.minimum(d, _circle_distance(c, n, e))
        for i, b in enumerate(self.pool_boxes):
            if layout[1] >> i & 1:
                d = np.minimum(d, _box_distance(b, n, e))
        return np.maximum(d, 0.0)

    @cached_property
    def _raster_grid(self) -> tuple[np.ndarray, np.ndarray]:
        a, res = self.arena, _RASTER_M
        n = a.north_min_m + res * (np.arange(int(np.ceil((a.north_max_m - a.north_min_m) / res))) + 0.5)
        e = a.east_min_m + res * (np.arange(int(np.ceil((a.east_max_m - a.east_min_m) / res))) + 0.5)
        return np.meshgrid(n, e, indexing="ij")

    @cached_property
    def _obstacle_rasters(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower bounds of the clearance to the walls alone, and to each pool obstacle alone
        (circles, then boxes), on the raster grid (float32, rounded down)."""
        nn, ee = self._raster_grid
        slack = _RASTER_M * math.sqrt(0.5) + 1e-3  # the cell's half diagonal, and float32 rounding
        walls = self.point_clearance(nn, ee, (0, 0)) - slack
        each = [_circle_distance(c, nn, ee) for c in self.pool_circles] + [_box_distance(b, nn, ee)
                                                                           for b in self.pool_boxes]
        return walls.astype(np.float32), (np.array(each) - slack).astype(np.float32)

    def layout_raster(self, layout: tuple[int, int]) -> np.ndarray:
        """Lower bounds of the point clearance of one drawn layout on the raster grid, for
        :meth:`sample_free_point`."""
        walls, each = self._obstacle_rasters
        nc = len(self.pool_circles)
        present = [i for i in range(nc) if layout[0] >> i & 1]
        present += [nc + i for i in range(len(self.pool_boxes)) if layout[1] >> i & 1]
        return np.minimum(walls, each[present].min(axis=0)) if present else walls.copy()

    @cached_property
    def _clearance_raster(self) -> list[list[float]]:
        """Lower bounds of the point clearance on a ``_RASTER_M`` grid (row = North index).

        Clearance is 1-Lipschitz, so its value at a cell centre minus half the cell
        diagonal bounds it from below everywhere in the cell. Kept as nested lists:
        the sampler reads single cells, which is faster on lists than on arrays.
        """
        nn, ee = self._raster_grid
        return (self.point_clearance(nn, ee) - _RASTER_M * math.sqrt(0.5)).tolist()

    def sample_free_point(self, rng: np.random.Generator, clearance_m: float,
                          near: tuple[float, float] | None = None, min_distance_m: float = 0.0,
                          max_distance_m: float = math.inf, raster: np.ndarray | None = None
                          ) -> tuple[float, float]:
        """A uniform point with at least ``clearance_m`` to every obstacle and wall (and
        within the distance band from ``near``), by rejection against the clearance raster
        (of the whole pool, or ``raster`` = :meth:`layout_raster` of one drawn layout)."""
        a, inv = self.arena, 1.0 / _RASTER_M
        lower = self._clearance_raster if raster is None else raster
        span_n, span_e = a.north_max_m - a.north_min_m, a.east_max_m - a.east_min_m
        lo2, hi2 = min_distance_m * min_distance_m, max_distance_m * max_distance_m
        for _ in range(20_000):
            dn, de = rng.random() * span_n, rng.random() * span_e
            if lower[int(dn * inv)][int(de * inv)] < clearance_m:
                continue
            n, e = a.north_min_m + dn, a.east_min_m + de
            if near is not None:
                d2 = (n - near[0]) ** 2 + (e - near[1]) ** 2
                if d2 < lo2 or d2 > hi2:
                    continue
            return n, e
        raise ScenarioError(f"scenario {self.name!r}: no free point with clearance {clearance_m} m "
                            f"(and distance {min_distance_m}..{max_distance_m} m from {near}) found; "
                            "the arena is too crowded for the requested clearance")


_RASTER_M = 0.25


def _mask(present: np.ndarray) -> int:
    """Bits 0.. of ``present`` as the FMU's signed 32-bit mask."""
    m = sum(1 << i for i in np.flatnonzero(present).tolist())
    return m - (1 << 32) if m >= 1 << 31 else m


def _circle_distance(c: Circle, n: np.ndarray, e: np.ndarray) -> np.ndarray:
    return np.hypot(n - c.north_m, e - c.east_m) - c.radius_m


def _box_distance(b: Box, n: np.ndarray, e: np.ndarray) -> np.ndarray:
    ca, sa = math.cos(math.radians(b.angle_deg)), math.sin(math.radians(b.angle_deg))
    x = (n - b.north_m) * ca + (e - b.east_m) * sa
    y = -(n - b.north_m) * sa + (e - b.east_m) * ca
    dx, dy = np.abs(x) - b.half_length_m, np.abs(y) - b.half_width_m
    return np.hypot(np.maximum(dx, 0), np.maximum(dy, 0)) + np.minimum(np.maximum(dx, dy), 0)


# ------------------------------------------------------------------- loading
def _validate(s: Scenario, where: str) -> None:
    a = s.arena
    if not (a.north_max_m - a.north_min_m >= 5 and a.east_max_m - a.east_min_m >= 5):
        raise ScenarioError(f"{where}: arena must be at least 5 m x 5 m; check its *_min_m < *_max_m")
    for i, c in enumerate(s.circles):
        if c.radius_m <= 0:
            raise ScenarioError(f"{where}: circles[{i}].radius_m = {c.radius_m} must be positive")
        if not (a.north_min_m <= c.north_m <= a.north_max_m and a.east_min_m <= c.east_m <= a.east_max_m):
            raise ScenarioError(f"{where}: circles[{i}] centre ({c.north_m}, {c.east_m}) lies outside the arena")
    for i, b in enumerate(s.boxes):
        if b.half_length_m <= 0 or b.half_width_m <= 0:
            raise ScenarioError(f"{where}: boxes[{i}] half extents must be positive")
        if not (a.north_min_m <= b.north_m <= a.north_max_m and a.east_min_m <= b.east_m <= a.east_max_m):
            raise ScenarioError(f"{where}: boxes[{i}] centre ({b.north_m}, {b.east_m}) lies outside the arena")
    from aquashield.sim_fmu.layout import MAX_BOXES, MAX_CIRCLES, MAX_WAVE_COMPONENTS

    r = s.random_layout
    if r.circles < 0 or r.boxes < 0:
        raise ScenarioError(f"{where}: random_layout.circles = {r.circles} and random_layout.boxes = {r.boxes} "
                            "must not be negative")
    if len(s.pool_circles) > MAX_CIRCLES or len(s.pool_boxes) > MAX_BOXES:
        raise ScenarioError(f"{where}: {len(s.pool_circles)} circles and {len(s.pool_boxes)} boxes (listed plus "
                            f"random_layout's); at most {MAX_CIRCLES} circles and {MAX_BOXES} boxes are supported")
    if not 0.0 < r.presence <= 1.0:
        raise ScenarioError(f"{where}: random_layout.presence = {r.presence} must lie in (0, 1] (1: a fixed layout)")
    for key in ("circle_radius_m", "box_half_length_m", "box_half_width_m"):
        if getattr(r, key)[0] <= 0:
            raise ScenarioError(f"{where}: random_layout.{key} = {list(getattr(r, key))} must be positive")
    if not 1 <= s.sea.components <= MAX_WAVE_COMPONENTS:
        raise ScenarioError(f"{where}: sea.components = {s.sea.components} must be in [1, {MAX_WAVE_COMPONENTS}]")
    if s.current.speed_mps < 0 or s.current.speed_spread_mps < 0:
        raise ScenarioError(f"{where}: current.speed_mps = {s.current.speed_mps} and current.speed_spread_mps = "
                            f"{s.current.speed_spread_mps} must not be negative")
    if not 0 <= s.current.direction_spread_deg <= 180:
        raise ScenarioError(f"{where}: current.direction_spread_deg = {s.current.direction_spread_deg} must lie in "
                            "[0, 180] (180: any direction)")
    if not s.sea.hs_min_m <= s.sea.hs_m <= s.sea.hs_max_m:
        raise ScenarioError(f"{where}: sea.hs_m = {s.sea.hs_m} must lie in [sea.hs_min_m, sea.hs_max_m] = "
                            f"[{s.sea.hs_min_m}, {s.sea.hs_max_m}]")
    if s.sensors.lidar_range_m <= 0:
        raise ScenarioError(f"{where}: sensors.lidar_range_m = {s.sensors.lidar_range_m} must be positive")
    if s.start.mode is StartMode.FIXED and not s.start.poses:
        raise ScenarioError(f'{where}: start.mode = "fixed" needs start.poses = [[north_m, east_m, heading_deg], ...]')
    if s.targets.mode is TargetMode.SEQUENCE and not s.targets.points:
        raise ScenarioError(f"{where}: targets.mode = \"sequence\" needs targets.points = [[north_m, east_m], ...]")
    for i, (n, e) in enumerate(s.targets.points):
        if s.point_clearance(np.array([n]), np.array([e]))[0] <= s.targets.radius_m:
            raise ScenarioError(f"{where}: targets.points[{i}] = ({n}, {e}) is inside or touching an obstacle")
    for i, (n, e, _) in enumerate(s.start.poses):
        if s.point_clearance(np.array([n]), np.array([e]))[0] < 1.2:
            raise ScenarioError(f"{where}: start.poses[{i}] = ({n}, {e}) leaves the hull touching an obstacle")
    if s.episode.time_limit_s <= 0:
        raise ScenarioError(f"{where}: episode.time_limit_s must be positive")
    check_collision_margin(s.episode.collision_margin_m, f"{where}: episode.collision_margin_m")
    s.faults.validate(where)


MAX_COLLISION_MARGIN_M = 1.0
"""Margins stay below this: the shipped scenarios start a boat with its centre 2.5 m from
any obstacle, about 1.4 m for the hull's corners, and a margin near that would end
episodes as they begin."""


def check_collision_margin(margin_m: float, what: str) -> float:
    """``margin_m`` if it is a usable collision margin, else a :class:`ScenarioError` naming ``what``."""
    if not (math.isfinite(margin_m) and 0.0 <= margin_m < MAX_COLLISION_MARGIN_M):
        raise ScenarioError(f"{what} = {margin_m} must lie in [0, {MAX_COLLISION_MARGIN_M}) metres "
                            "(0: a collision at contact)")
    return margin_m


def with_collision_margin(spec: str | Path | Scenario, margin_m: float) -> Scenario:
    """The scenario ``spec`` with its ``episode.collision_margin_m`` set to ``margin_m``."""
    sc = load_scenario(spec)
    check_collision_margin(margin_m, "collision margin")
    return replace(sc, episode=replace(sc.episode, collision_margin_m=margin_m))


def load_scenario(spec: str | Path | Scenario) -> Scenario:
    """Loads a scenario by shipped name (``"training"``), by path, or passes one through."""
    if isinstance(spec, Scenario):
        return spec
    path = Path(spec)
    if isinstance(spec, str) and not path.suffix and "/" not in spec:
        path = SCENARIO_DIR / f"{spec}.toml"
        if not path.is_file():
            shipped = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
            raise ScenarioError(f"no scenario named {spec!r}; shipped scenarios are {shipped}, or give a path")
    try:
        scenario = config.load(Scenario, path, "scenario", rename={"circle": "circles", "box": "boxes"},
                               defaults={"name": path.stem})
    except config.ConfigError as e:
        raise ScenarioError(str(e)) from None
    _validate(scenario, str(path))
    return scenario

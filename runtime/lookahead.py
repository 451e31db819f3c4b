"""The lookahead layer: obstacles remembered, and each command flown ahead with the boat's model.

The shield's properties judge the 17-input observation, which holds neither the boat's speed
and yaw rate nor anything outside the lidar's front half-plane; a boat that backs, pivots or
turns under way collides where those matter. This layer uses what the filter knows beyond
the observation:

* :class:`ObstacleMemory` keeps the lidar's echoes as points in the local North-East frame
  for ``memory_s`` seconds (ArduPilot Rover's object database, ``OA_DB_EXPIRE`` and
  ``OA_DB_SIZE``, keeps what its proximity sensor saw in the same way, so that the vehicle
  avoids what has left the sensor's view). A point that a later ray sees through (the ray
  reads farther than the point, along the point's bearing) is forgotten.
* :class:`FreeSpace` keeps where the lidar has seen open water, or the hull has been; astern
  of a boat that has not turned is unknown.
* :class:`Lookahead` flies a motor command ahead with :class:`~aquashield.runtime.hull.Hull`
  from the boat's current state, carried by the estimated drift: the command held for
  ``hold_s``, then the stop (both motors full astern until the forward speed is down to
  ``stop_speed_mps``, then both at zero) to ``horizon_s``. The command is *clear* when the
  hull's rectangle keeps ``margin_m`` from every remembered point along that path (inside the
  margin already: when the path ends farther out) and its outline stays in water seen free:
  the boat can take it now and still stop short of everything it has seen. A command that is
  not clear is replaced by the nearest clear candidate (a predictive safety filter with the
  stop as its backup); when none is clear, by the stop, or the candidate keeping the most
  clearance (:class:`~aquashield.runtime.control.ControlStep`).

Everything here is plain Python and NumPy: one trajectory (30 periods of RK4) costs about
a quarter of a millisecond, and the candidates are flown only when the policy's command is not
clear.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from aquashield.core.config import bounded
from aquashield.core.contract import CONTROL_PERIOD_S, N_RAYS, RAY_ANGLES_DEG, STOP_SPEED_MPS, stop_powers
from aquashield.runtime.hull import Hull, State, through_water

_RAY_OFFSETS = -np.radians(np.asarray(RAY_ANGLES_DEG))
"""Ray directions relative to the heading, clockwise (the NED yaw sense)."""
_RAY_STEP = float(_RAY_OFFSETS[1] - _RAY_OFFSETS[0])
_SEE_THROUGH_RAD = math.radians(2.0)
"""A remembered point this close to a ray's bearing is on the ray (seen through if it reads farther)."""
_OUTLINE_SPACING_M = 0.25
"""Spacing of the body-frame points on the hull's outline checked against the free space."""
_DRIFT_GAP_S = 0.5
"""Scans further apart than this do not update the drift estimate."""
_FAN_STEPS = 7
"""Directions of the free-space fan per gap between two rays (about 1.8 degrees apart)."""
_MAX_FAN_RANGE_M = 60.0
_CONTACT_FLOOR_M = 0.05
"""Inside the margin, no path may bring the hull closer than this to a remembered echo."""


def _hull_grid(half_length: float, half_beam: float, outline: bool) -> np.ndarray:
    """(K, 2) body-frame points about ``_OUTLINE_SPACING_M`` apart over the hull's rectangle, or
    on its outline only."""
    xs = np.linspace(-half_length, half_length, 1 + math.ceil(2 * half_length / _OUTLINE_SPACING_M))
    ys = np.linspace(-half_beam, half_beam, 1 + math.ceil(2 * half_beam / _OUTLINE_SPACING_M))
    return np.array([(x, y) for x in xs for y in ys
                     if not outline or x in (xs[0], xs[-1]) or y in (ys[0], ys[-1])])


@dataclass(frozen=True)
class LookaheadConfig:
    """Settings of the lookahead layer (the runtime config's ``[lookahead]`` table)."""

    enabled: bool = True
    """Whether the layer runs (it needs the filter's state: the daemon and the evaluation give it)."""
    hold_s: float = bounded(1.5, ge=CONTROL_PERIOD_S)
    """How long a candidate command is held in the prediction before the stop."""
    horizon_s: float = bounded(3.0, gt=0.0)
    """Length of the predicted path (the held command, then the stop)."""
    margin_m: float = bounded(0.5, ge=0.0)
    """Clearance kept between the hull's rectangle and every remembered point."""
    dip_m: float = bounded(0.1, ge=0.0)
    """Where the hull is already inside the margin (pushed there by waves and current), a path
    is clear when it ends farther out than the hull is now and never comes more than this much
    closer on the way: the way out of a drift onto an obstacle, a turn away, first swings the
    stern a little towards it."""
    stop_speed_mps: float = bounded(STOP_SPEED_MPS, ge=0.0)
    """The stop's motors go from full astern to zero once the forward speed is this low."""
    memory_s: float = bounded(30.0, gt=0.0)
    """Seconds a lidar echo is remembered (ArduPilot's ``OA_DB_EXPIRE``)."""
    memory_points: int = bounded(4000, ge=1)
    """Most echoes remembered; the oldest go first (``OA_DB_SIZE``)."""
    cell_m: float = bounded(0.2, gt=0.0)
    """Echoes closer together than this are one point (the newest kept)."""
    unknown_space: bool = True
    """Whether a path must also keep the hull in water seen free (:class:`FreeSpace`): the lidar
    sees the front half-plane only, so a boat that backs or swings its stern goes where it has
    not looked."""
    free_cell_m: float = bounded(0.25, gt=0.0)
    """Cell of the free-space grid."""
    free_extent_m: float = bounded(200.0, gt=0.0)
    """Side of the free-space grid, centred on the first scan (beyond it: unknown)."""
    payload_kg: float = bounded(25.0, ge=0.0, le=100.0)
    """Payload aboard, for the hull's mass and inertia."""
    drift_time_s: float = bounded(3.0, gt=0.0)
    """Time constant of the drift estimate: the boat's motion that the model does not explain
    (current, the waves' mean drift), low-passed, and carried along every predicted path."""
    drift_max_mps: float = bounded(1.0, ge=0.0)
    """Largest drift speed the estimate may reach."""
    pose_time_s: float = bounded(3.0, ge=0.0)
    """On the boat, the layer's position is the filter's velocity integrated, pulled towards the
    filter's position with this time constant (:class:`PoseSmoother`; 0: the filter's position):
    a GPS-corrected position jumps by tens of centimetres from one cycle to the next, and the
    remembered echoes would jump with it. The simulator's evaluation gives the true pose."""

    def __post_init__(self) -> None:
        if self.hold_s > self.horizon_s:
            raise ValueError(f"lookahead hold_s={self.hold_s} exceeds horizon_s={self.horizon_s}; "
                             "the held command is part of the predicted path")


class ObstacleMemory:
    """The lidar's echoes of the last ``memory_s`` seconds, as points in the local frame."""

    def __init__(self, memory_s: float = 30.0, capacity: int = 4000, cell_m: float = 0.2):
        self.memory_s, self.capacity, self.cell_m = memory_s, capacity, cell_m
        self.points = np.zeros((0, 2))
        """(P, 2) north, east of each remembered echo (m)."""
        self.seen_s = np.zeros(0)
        self._cells = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return len(self.seen_s)

    def clear(self) -> None:
        self.points, self.seen_s, self._cells = np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)

    def drop(self, mask: np.ndarray) -> None:
        """Forgets the points where ``mask`` is true."""
        keep = ~mask
        self.points, self.seen_s, self._cells = self.points[keep], self.seen_s[keep], self._cells[keep]

    def _cell(self, pts: np.ndarray) -> np.ndarray:
        q = np.floor(pts / self.cell_m).astype(np.int64)
        return q[:, 0] * 2_000_003 + q[:, 1]

    def add(self, t_s: float, north_m: float, east_m: float, heading_rad: float, ranges_m: np.ndarray,
            range_max_m: float) -> None:
        """Records one scan at time ``t_s`` from the pose given: every ray that reads short of
        ``range_max_m`` is an echo; remembered points that a ray now sees through are dropped."""
        ranges = np.asarray(ranges_m, float)
        directions = heading_rad + _RAY_OFFSETS
        keep = self.seen_s > t_s - self.memory_s
        if len(self.seen_s):
            d = self.points - (north_m, east_m)
            dist = np.hypot(d[:, 0], d[:, 1])
            rel = (np.arctan2(d[:, 1], d[:, 0]) - heading_rad + math.pi) % (2 * math.pi) - math.pi
            ray = np.clip(np.rint((rel - _RAY_OFFSETS[0]) / _RAY_STEP).astype(np.int64), 0, len(ranges) - 1)
            on_ray = np.abs(rel - _RAY_OFFSETS[ray]) < _SEE_THROUGH_RAD
            keep &= ~(on_ray & (dist < ranges[ray] - 2.0 * self.cell_m))
        hit = ranges < range_max_m * (1.0 - 1e-6)
        new = np.stack([north_m + ranges[hit] * np.cos(directions[hit]),
                        east_m + ranges[hit] * np.sin(directions[hit])], axis=1)
        cells = self._cell(new)
        keep &= ~np.isin(self._cells, cells)  # the newest echo of a cell replaces the older one
        self.points = np.concatenate([self.points[keep], new])[-self.capacity:]
        self.seen_s = np.concatenate([self.seen_s[keep], np.full(len(new), t_s)])[-self.capacity:]
        self._cells = np.concatenate([self._cells[keep], cells])[-self.capacity:]


class FreeSpace:
    """Where the lidar has seen open water, or the hull has been, in the last ``memory_s`` seconds.

    A square grid of ``cell_m`` cells, ``extent_m`` on a side, centred where the first scan was
    taken; each cell holds the last time it was seen free (float32). A scan marks free the fan
    between each pair of neighbouring rays out to the nearer of their two readings, short of the
    echo by a cell: the water between two rays that both read 6 m is taken as open to 6 m, as
    a planner over a range scan takes it. Space never seen, and space outside the grid, is
    unknown: the lidar covers the front half-plane only, and what lies astern of a boat that
    has not turned is unknown until it has."""

    def __init__(self, memory_s: float = 30.0, cell_m: float = 0.25, extent_m: float = 200.0):
        self.memory_s, self.cell_m = memory_s, cell_m
        self.size = max(1, math.ceil(extent_m / cell_m))
        self.seen_s = np.full((self.size, self.size), -np.inf, np.float32)
        self.origin: tuple[float, float] | None = None
        """(north, east) of the grid's corner; None until the first scan."""
        sub = np.linspace(0.0, 1.0, _FAN_STEPS, endpoint=False)
        self._fan = np.concatenate([_RAY_OFFSETS[:-1, None] + sub[None, :] * _RAY_STEP, _RAY_OFFSETS[-1:, None]],
                                   axis=None)
        """Directions of the fan, relative to the heading; direction j lies between rays
        ``_left[j]`` and ``_left[j] + 1`` (the last is the last ray)."""
        self._left = np.minimum(np.arange(len(self._fan)) // _FAN_STEPS, N_RAYS - 1)
        self._on_ray = np.arange(len(self._fan)) % _FAN_STEPS == 0
        self._radii = np.arange(0.0, _MAX_FAN_RANGE_M, 0.5 * cell_m)

    def clear(self) -> None:
        self.seen_s.fill(-np.inf)
        self.origin = None

    def _cells(self, north: np.ndarray, east: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Grid indices of points, and which of them fall inside the grid."""
        i = np.floor((north - self.origin[0]) / self.cell_m).astype(np.int64)
        j = np.floor((east - self.origin[1]) / self.cell_m).astype(np.int64)
        inside = (i >= 0) & (i < self.size) & (j >= 0) & (j < self.size)
        return np.where(inside, i, 0), np.where(inside, j, 0), inside

    def mark(self, north: np.ndarray, east: np.ndarray, t_s: float) -> None:
        """Marks the points' cells free at ``t_s``."""
        i, j, inside = self._cells(north, east)
        self.seen_s[i[inside], j[inside]] = t_s

    def add(self, t_s: float, north_m: float, east_m: float, heading_rad: float, ranges_m: np.ndarray,
            range_max_m: float) -> None:
        """Marks free the fan of one scan taken at the pose given (see the class docstring)."""
        if self.origin is None:
            half = 0.5 * self.size * self.cell_m
            self.origin = (north_m - half, east_m - half)
        r = np.minimum(np.asarray(ranges_m, float), range_max_m)
        nxt = r[np.minimum(self._left + 1, N_RAYS - 1)]
        reach = np.where(self._on_ray, r[self._left], np.minimum(r[self._left], nxt))
        reach = np.where(reach >= range_max_m * (1.0 - 1e-6), reach, reach - self.cell_m)
        a = heading_rad + self._fan
        radii = self._radii[self._radii < range_max_m]
        use = radii[None, :] < reach[:, None]
        rad = np.broadcast_to(radii[None, :], use.shape)[use]
        ang = np.broadcast_to(a[:, None], use.shape)[use]
        self.mark(north_m + rad * np.cos(ang), east_m + rad * np.sin(ang), t_s)

    def known_free(self, north: np.ndarray, east: np.ndarray, t_s: float) -> np.ndarray:
        """Per point, whether its cell was seen free within the last ``memory_s`` seconds."""
        if self.origin is None:
            return np.zeros(np.shape(north), bool)
        i, j, inside = self._cells(north, east)
        return inside & (self.seen_s[i, j] > t_s - self.memory_s)


class PoseSmoother:
    """A smooth position for the lookahead from a filter's estimate: each cycle the velocity over
    ground moves it, and it is pulled towards the filter's position with time constant
    ``time_s`` (a complementary filter: the velocity's smoothness over seconds, the position's
    accuracy over longer). ``time_s = 0`` passes the filter's position through."""

    def __init__(self, time_s: float):
        self.time_s = time_s
        self._last: tuple[float, float, float] | None = None  # t, north, east

    def __call__(self, t_s: float, north_m: float, east_m: float, vel_north: float, vel_east: float
                 ) -> tuple[float, float]:
        last = self._last
        dt = math.nan if last is None else t_s - last[0]
        if self.time_s <= 0.0 or last is None or not 0.0 < dt <= _DRIFT_GAP_S:
            n, e = north_m, east_m
        else:
            pull = min(1.0, dt / self.time_s)
            n = last[1] + vel_north * dt
            e = last[2] + vel_east * dt
            n, e = n + pull * (north_m - n), e + pull * (east_m - e)
        self._last = (t_s, n, e)
        return n, e


class GroundVelocity:
    """Velocity over ground (north, east) from a position track: the slope of a least-squares
    line through the positions of the last ``window_s`` seconds. The daemon's filter estimates
    the speed along the heading, not sideways; a boat set sideways by a current shows it only
    in its track, and the slope over seconds averages the GPS noise out (0.3 m of jitter over a
    3 s window of 10 Hz positions: a few cm/s)."""

    def __init__(self, window_s: float = 3.0):
        self.window_s = window_s
        self._track: deque[tuple[float, float, float]] = deque()

    def __call__(self, t_s: float, north_m: float, east_m: float) -> tuple[float, float] | None:
        """The velocity with the position at ``t_s`` added; None until the track spans a second."""
        tr = self._track
        if tr and not 0.0 < t_s - tr[-1][0] <= _DRIFT_GAP_S:
            tr.clear()  # a gap, or time going back: a new track
        tr.append((t_s, north_m, east_m))
        while tr[0][0] < t_s - self.window_s:
            tr.popleft()
        if t_s - tr[0][0] < 1.0:
            return None
        a = np.asarray(tr)
        t = a[:, 0] - a[:, 0].mean()
        tt = float(t @ t)
        return float(t @ a[:, 1]) / tt, float(t @ a[:, 2]) / tt


@dataclass(frozen=True)
class Vehicle:
    """What the control step knows of the boat beyond the observation: the filter's estimate
    on the boat (the simulator's truth in evaluation) and the lidar in metres."""

    t_s: float
    """Time of the estimate (s, monotonic)."""
    state: State
    """(north, east, heading, surge, sway, yaw rate, left and right propeller speed), as
    :mod:`aquashield.runtime.hull` defines them."""
    ranges_m: np.ndarray
    """The lidar's 15 ranges (m), the contract's order."""
    range_max_m: float
    """The lidar's range: a ray that reads it saw nothing."""


@dataclass(frozen=True)
class Look:
    """The lookahead's judgement of one command."""

    clear: bool
    clearance_m: float = math.inf
    """The least distance between the hull's rectangle and a remembered point along the path."""
    contact_s: float | None = None
    """Predicted time at which the path first comes closer than it may (None: clear)."""
    unknown: bool = False
    """Whether the path is not clear because it takes the hull into water not seen free."""


class Lookahead:
    """The lookahead layer of one boat (see the module docstring)."""

    def __init__(self, config: LookaheadConfig | None = None):
        self.config = config or LookaheadConfig()
        c = self.config
        self.hull = Hull(c.payload_kg)
        self.memory = ObstacleMemory(c.memory_s, c.memory_points, c.cell_m)
        self.free = FreeSpace(c.memory_s, c.free_cell_m, c.free_extent_m) if c.unknown_space else None
        self._t = 0.0
        self.drift = (0.0, 0.0)
        """Estimated drift (north, east, m/s): what moves the boat beyond the model's own motion."""
        self._last: tuple[float, State, tuple[float, float]] | None = None
        self._water: tuple[float, float] | None = None
        """The model's surge and sway through the water, integrated from the commands sent."""
        self._hold = max(1, round(c.hold_s / CONTROL_PERIOD_S))
        self._steps = max(self._hold, round(c.horizon_s / CONTROL_PERIOD_S))
        self._half = (0.5 * self.hull.length_m, 0.5 * self.hull.beam_m)
        inset = c.free_cell_m
        self._inset = _hull_grid(max(0.0, self._half[0] - inset), max(0.0, self._half[1] - inset), outline=True)
        """The hull's outline drawn a free-space cell inside: the points that must stay in water
        seen free (a hull that moves by less than a cell stays in the cells its footprint marked)."""
        self._footprint = _hull_grid(*self._half, outline=False)
        self.checks = 0
        """Commands flown ahead so far."""

    def commanded(self, motors: Sequence[float]) -> None:
        """The motor powers sent after the last :meth:`observe` (for the drift estimate)."""
        if self._last is not None:
            self._last = (self._last[0], self._last[1], (float(motors[0]), float(motors[1])))

    def _update_drift(self, vehicle: Vehicle) -> None:
        """The drift is the over-ground velocity less the velocity through the water that the
        model gives for the commands sent (integrated alongside, from the measured heading and
        yaw rate), low-passed: a boat at rest with its motors off that keeps moving is carried."""
        x = vehicle.state
        last, self._last = self._last, (vehicle.t_s, x, (math.nan, math.nan))
        dt = math.nan if last is None else vehicle.t_s - last[0]
        if last is None or math.isnan(last[2][0]) or not 0.0 < dt <= _DRIFT_GAP_S or self._water is None:
            self._water = (x[3], x[4])  # no history: take the motion as through the water
            return
        lx = last[1]
        w = self.hull.step((0.0, 0.0, lx[2], self._water[0], self._water[1], lx[5], lx[6], lx[7]), last[2], dt)
        self._water = (w[3], w[4])
        c, s = math.cos(x[2]), math.sin(x[2])
        over_n, over_e = x[3] * c - x[4] * s, x[3] * s + x[4] * c
        water_n, water_e = w[3] * c - w[4] * s, w[3] * s + w[4] * c
        gain = min(1.0, dt / self.config.drift_time_s)
        dn = self.drift[0] + gain * (over_n - water_n - self.drift[0])
        de = self.drift[1] + gain * (over_e - water_e - self.drift[1])
        speed, top = math.hypot(dn, de), self.config.drift_max_mps
        scale = 1.0 if speed <= top else top / speed
        self.drift = (dn * scale, de * scale)

    def observe(self, vehicle: Vehicle) -> None:
        """Remembers the vehicle's lidar scan, taken at its pose (and the water under its hull),
        and updates the drift estimate from where the last command took the boat."""
        x = vehicle.state
        self._update_drift(vehicle)
        self._t = vehicle.t_s
        self.memory.add(vehicle.t_s, x[0], x[1], x[2], vehicle.ranges_m, vehicle.range_max_m)
        self._forget_under_hull(x)
        if self.free is not None:
            self.free.add(vehicle.t_s, x[0], x[1], x[2], vehicle.ranges_m, vehicle.range_max_m)
            n, e = self._hull_points(np.asarray(x[:3])[None, :], self._footprint)
            self.free.mark(n, e, vehicle.t_s)

    def _forget_under_hull(self, x: State) -> None:
        """Drops the remembered echoes under the hull at its pose ``x``: the hull is there, so
        they are stale, or were placed from a pose estimate that was off."""
        pts = self.memory.points
        if not len(pts):
            return
        dn, de = pts[:, 0] - x[0], pts[:, 1] - x[1]
        c, s = math.cos(x[2]), math.sin(x[2])
        under = (np.abs(dn * c + de * s) < self._half[0]) & (np.abs(de * c - dn * s) < self._half[1])
        if under.any():
            self.memory.drop(under)

    def clear(self) -> None:
        """Forgets every echo, all free space and the drift (a new start, a new layout)."""
        self.memory.clear()
        self.drift, self._last, self._water = (0.0, 0.0), None, None
        if self.free is not None:
            self.free.clear()

    @staticmethod
    def _hull_points(poses: np.ndarray, body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """North and east of the body-frame points ``body`` (K, 2) at each pose (T, 3): (T, K) each."""
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        x, y = body[None, :, 0], body[None, :, 1]
        return poses[:, 0:1] + x * c - y * s, poses[:, 1:2] + x * s + y * c

    def stop_powers(self, surge_mps: float) -> tuple[float, float]:
        """The stop's motor powers at forward speed ``surge_mps``
        (:func:`~aquashield.core.contract.stop_powers`)."""
        return stop_powers(surge_mps, self.config.stop_speed_mps)

    def path(self, state: State, powers: Sequence[float] | None) -> np.ndarray:
        """(T, 3) predicted north, east, heading at each period: ``powers`` held, then the stop
        (``powers`` None: the stop from now)."""
        hold = 0 if powers is None else self._hold
        p = None if powers is None else (float(powers[0]), float(powers[1]))
        stop = self.stop_powers
        states = self.hull.rollout(through_water(state, self.drift), lambda k, x: p if k < hold else stop(x[3]),
                                   self._steps, CONTROL_PERIOD_S, self.drift)
        return np.array([s[:3] for s in states])

    def look(self, state: State, powers: Sequence[float] | None) -> Look:
        """Whether ``powers`` (None: the stop) is clear from ``state``.

        A path is clear when the hull keeps ``margin_m`` from every remembered echo all along it
        (where the hull is already closer than that: when the path ends farther out than the hull
        is now, coming at most ``dip_m`` closer on the way, so that a boat pushed inside the
        margin may still move away) and, with ``unknown_space``, keeps its outline (drawn a cell
        inside) in water seen free."""
        self.checks += 1
        pts = self.memory.points
        if not len(pts) and self.free is None:
            return Look(True)
        path = self.path(state, powers)
        gap = self._clearance(state, path, pts)
        now, margin = float(gap[0]), self.config.margin_m
        least = float(gap[1:].min())
        if now >= margin:
            low = gap[1:] < margin
        else:  # inside the margin: the path must end farther out than the hull is now, dipping little
            low = gap[1:] < max(_CONTACT_FLOOR_M, now - self.config.dip_m)
            if not low.any() and gap[-1] <= now:
                low[-1] = True
        if low.any():
            return Look(False, least, (int(np.argmax(low)) + 1) * CONTROL_PERIOD_S)
        if self.free is not None:
            n, e = self._hull_points(path, self._inset)
            unknown = ~self.free.known_free(n, e, self._t).all(axis=1)
            if unknown.any():
                return Look(False, least, (int(np.argmax(unknown)) + 1) * CONTROL_PERIOD_S, unknown=True)
        return Look(True, least)

    def clearance_at(self, state: State) -> float:
        """The distance from the hull at ``state``'s pose to the nearest remembered echo (inf: none)."""
        return float(self._clearance(state, np.asarray(state[:3], float)[None, :], self.memory.points)[0])

    def _clearance(self, state: State, path: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """(T + 1,) distance from the hull to the nearest remembered echo, now and at each period
        of ``path`` (inf where none is in reach)."""
        out = np.full(len(path) + 1, np.inf)
        if not len(pts):
            return out
        margin = self.config.margin_m
        reach = float(np.hypot(path[:, 0] - state[0], path[:, 1] - state[1]).max()) + math.hypot(*self._half) + margin
        d = pts - (state[0], state[1])
        near = pts[np.einsum("ij,ij->i", d, d) <= reach * reach]
        if not len(near):
            return out
        poses = np.vstack([np.asarray(state[:3])[None, :], path])
        dn = near[None, :, 0] - poses[:, 0:1]
        de = near[None, :, 1] - poses[:, 1:2]
        c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
        gx = np.maximum(np.abs(dn * c + de * s) - self._half[0], 0.0)
        gy = np.maximum(np.abs(de * c - dn * s) - self._half[1], 0.0)
        return np.sqrt((gx * gx + gy * gy).min(axis=1))

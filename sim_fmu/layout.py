"""The FMU's variable layout: one table that generates both sides of the interface.

Every scalar variable of the AquaDrone FMU is declared here once. From this table
:mod:`aquashield.sim_fmu.build` generates ``modelDescription.xml`` and the C header
``aq_layout.h`` (value-reference offsets and start values), so the XML and the C
code can never disagree about a value reference.

Value references: Real variables take ``0 .. n_real-1``; Integer variables take
``n_real .. n_real+n_int-1`` (unique across types, which keeps every FMI tool happy).
Per-boat variables sit in blocks of ``BOAT_REAL_STRIDE`` (resp. ``BOAT_INT_STRIDE``)
starting at ``boat_real_base`` (resp. ``boat_int_base``), so the value reference of
``boat[k].<field>`` is ``base + k*stride + offset``.

Frames and units (Fossen 2021, ch. 2): the world frame is North-East-Down with the
origin at the arena's reference point; headings are measured clockwise from North;
the body frame has x forward and y to starboard. All angles are radians inside the
FMU (display unit degrees), all lengths metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum

from aquashield.core.contract import N_RAYS  # the lidar rays: the observation contract's

MAX_CIRCLES = 32
"""Capacity for circular obstacles (``nCircles`` of them are active; one bit each of a
boat's ``circleMask``)."""
MAX_BOXES = 16
"""Capacity for rotated-box obstacles (``nBoxes`` of them are active; one bit each of a
boat's ``boxMask``)."""
MAX_WAVE_COMPONENTS = 32
"""Capacity for the spectral wave components of each boat's sea."""

BOAT_REAL_STRIDE = 40
BOAT_INT_STRIDE = 4


class Causality(Enum):
    PARAMETER = "parameter"
    INPUT = "input"
    OUTPUT = "output"
    INDEPENDENT = "independent"


class VarType(Enum):
    REAL = "Real"
    INTEGER = "Integer"


@dataclass(frozen=True)
class Variable:
    """One FMI scalar variable."""

    name: str
    """FMI name, structured naming convention (``boat[3].north``)."""
    macro: str
    """C identifier stem for the generated header (``BOAT_NORTH``)."""
    type: VarType
    causality: Causality
    description: str
    start: float | None = None
    """Start value (parameters and inputs); outputs are calculated and have none."""
    unit: str | None = None
    minimum: float | None = None
    maximum: float | None = None
    discrete: bool = False
    """Inputs only: ``variability="discrete"`` (changes between steps, e.g. reset data)."""


def _p(name, macro, start, unit=None, lo=None, hi=None, desc="", vtype=VarType.REAL):
    return Variable(name, macro, vtype, Causality.PARAMETER, desc, start, unit, lo, hi)


# ---------------------------------------------------------------- global parameters
# Defaults describe a 50 m x 50 m open basin in a moderate, slowly changing sea.
GLOBAL_REALS: list[Variable] = [
    _p("arena.northMin", "ARENA_NMIN", -25.0, "m", desc="Southern arena boundary"),
    _p("arena.northMax", "ARENA_NMAX", 25.0, "m", desc="Northern arena boundary"),
    _p("arena.eastMin", "ARENA_EMIN", -25.0, "m", desc="Western arena boundary"),
    _p("arena.eastMax", "ARENA_EMAX", 25.0, "m", desc="Eastern arena boundary"),
    _p("lidar.maxRange", "LIDAR_MAX_RANGE", 10.0, "m", 0.0, None,
       "Lidar maximum range; rays that hit nothing read this value"),
    _p("lidar.noiseStd", "LIDAR_NOISE_STD", 0.0, "m", 0.0, None,
       "Standard deviation of additive Gaussian range noise"),
    _p("gps.originLatitude", "GPS_LAT0", 45.4384, "deg", -89.0, 89.0,
       "Geodetic latitude of the NED origin (default: Lake Garda)"),
    _p("gps.originLongitude", "GPS_LON0", 10.6974, "deg", -180.0, 180.0,
       "Longitude of the NED origin"),
    _p("gps.noiseStd", "GPS_NOISE_STD", 0.5, "m", 0.0, None,
       "Standard deviation of the horizontal GPS error, per axis"),
    _p("gps.rate", "GPS_RATE", 5.0, "Hz", 0.0, None,
       "GPS fix rate; fixes are taken at the first communication point after each period"),
    _p("compass.noiseStd", "COMPASS_NOISE_STD", math.radians(1.0), "rad", 0.0, None,
       "Standard deviation of the compass heading noise"),
    _p("compass.bias", "COMPASS_BIAS", 0.0, "rad", -math.pi, math.pi,
       "Constant compass heading bias (e.g. uncompensated declination)"),
    _p("waves.Hs", "WAVES_HS", 0.3, "m", 0.0, None,
       "Initial significant wave height H_s (JONSWAP); 0 gives calm water"),
    _p("waves.Tp", "WAVES_TP", 2.5, "s", 0.0, None, "Peak period T_p of the JONSWAP spectrum"),
    _p("waves.gamma", "WAVES_GAMMA", 3.3, None, 1.0, 10.0, "JONSWAP peak enhancement factor"),
    _p("waves.direction", "WAVES_DIR", 0.0, "rad", None, None,
       "Initial mean direction the waves travel toward, clockwise from North"),
    _p("waves.spread", "WAVES_SPREAD", 4.0, None, 0.0, None,
       "Directional spreading exponent s of cos^(2s)((theta-theta0)/2); 0 = isotropic"),
    _p("waves.HsMin", "WAVES_HS_MIN", 0.2, "m", 0.0, None, "Lower bound of the drifting H_s"),
    _p("waves.HsMax", "WAVES_HS_MAX", 0.45, "m", 0.0, None, "Upper bound of the drifting H_s"),
    _p("waves.directionDrift", "WAVES_DIR_DRIFT", math.radians(30.0), "rad", 0.0, math.pi,
       "Largest deviation of the mean wave direction from its initial value"),
    _p("waves.driftTime", "WAVES_DRIFT_TIME", 60.0, "s", 0.0, None,
       "Correlation time of the sea-state drift (Ornstein-Uhlenbeck); 0 = stationary"),
    _p("current.speed", "CURRENT_SPEED", 0.0, "m/s", 0.0, None, "Uniform surface current speed"),
    _p("current.direction", "CURRENT_DIR", 0.0, "rad", None, None,
       "Direction the current flows toward, clockwise from North"),
    _p("current.speedSpread", "CURRENT_SPEED_SPREAD", 0.0, "m/s", 0.0, None,
       "At each boat reset its current speed is drawn uniformly within this much of current.speed "
       "(not below 0); 0 = every boat has current.speed"),
    _p("current.directionSpread", "CURRENT_DIR_SPREAD", 0.0, "rad", 0.0, math.pi,
       "At each boat reset its current direction is drawn uniformly within this much of "
       "current.direction; 0 = every boat has current.direction"),
    _p("hull.payload", "HULL_PAYLOAD", 25.0, "kg", 0.0, 100.0,
       "Payload mass carried on deck (Otter USV reference: 25 kg)"),
    _p("solver.step", "SOLVER_STEP", 0.05, "s", 0.0, None,
       "Internal RK4 step; communication steps are split into steps of at most this size"),
]
for i in range(MAX_CIRCLES):
    GLOBAL_REALS += [
        _p(f"circle[{i}].north", f"CIRCLE{i}_N", 0.0, "m", desc=f"Centre of circular obstacle {i}"),
        _p(f"circle[{i}].east", f"CIRCLE{i}_E", 0.0, "m", desc=f"Centre of circular obstacle {i}"),
        _p(f"circle[{i}].radius", f"CIRCLE{i}_R", 1.0, "m", 0.0, None,
           f"Radius of circular obstacle {i}"),
    ]
for i in range(MAX_BOXES):
    GLOBAL_REALS += [
        _p(f"box[{i}].north", f"BOX{i}_N", 0.0, "m", desc=f"Centre of box obstacle {i}"),
        _p(f"box[{i}].east", f"BOX{i}_E", 0.0, "m", desc=f"Centre of box obstacle {i}"),
        _p(f"box[{i}].halfLength", f"BOX{i}_HL", 1.0, "m", 0.0, None,
           f"Half extent of box {i} along its own axis"),
        _p(f"box[{i}].halfWidth", f"BOX{i}_HW", 1.0, "m", 0.0, None,
           f"Half extent of box {i} across its own axis"),
        _p(f"box[{i}].angle", f"BOX{i}_ANGLE", 0.0, "rad", None, None,
           f"Orientation of box {i}'s axis, clockwise from North"),
    ]

GLOBAL_INTS: list[Variable] = [
    _p("nCircles", "N_CIRCLES", 0, None, 0, MAX_CIRCLES, "Number of active circular obstacles",
       VarType.INTEGER),
    _p("nBoxes", "N_BOXES", 0, None, 0, MAX_BOXES, "Number of active box obstacles",
       VarType.INTEGER),
    _p("waves.components", "WAVES_NCOMP", 12, None, 1, MAX_WAVE_COMPONENTS,
       "Number of spectral wave components per boat", VarType.INTEGER),
    _p("seed", "SEED", 0, None, 0, 2**31 - 1, "Global seed, combined with each boat's resetSeed",
       VarType.INTEGER),
]


# ------------------------------------------------------------------- per-boat block
def boat_field(field: str, macro: str, vtype: VarType, causality: Causality, description: str,
              start: float | None = None, unit: str | None = None, minimum: float | None = None,
              maximum: float | None = None, discrete: bool = False) -> Variable:
    """A per-boat field: a :class:`Variable` named by its field; :meth:`Layout.variables`
    prefixes ``boat[k].`` for each boat."""
    return Variable(field, macro, vtype, causality, description, start, unit, minimum, maximum, discrete)


def _lidar_fields() -> list[Variable]:
    out = []
    for i in range(N_RAYS):
        angle = 90.0 - i * 180.0 / (N_RAYS - 1)
        out.append(boat_field(
            f"lidar[{i}]", f"BOAT_LIDAR{i}", VarType.REAL, Causality.OUTPUT,
            f"Lidar range of ray {i} at {angle:+.2f} deg from the bow (positive to port)", unit="m"))
    return out


BOAT_REAL_FIELDS: list[Variable] = [
    boat_field("leftPower", "BOAT_LEFT_POWER", VarType.REAL, Causality.INPUT,
              "Port motor command, -1 full reverse .. 1 full forward", 0.0, None, -1.0, 1.0),
    boat_field("rightPower", "BOAT_RIGHT_POWER", VarType.REAL, Causality.INPUT,
              "Starboard motor command, -1 full reverse .. 1 full forward", 0.0, None, -1.0, 1.0),
    boat_field("resetNorth", "BOAT_RESET_N", VarType.REAL, Causality.INPUT,
              "North position the boat takes when its episode counter changes", 0.0, "m",
              discrete=True),
    boat_field("resetEast", "BOAT_RESET_E", VarType.REAL, Causality.INPUT,
              "East position the boat takes when its episode counter changes", 0.0, "m",
              discrete=True),
    boat_field("resetHeading", "BOAT_RESET_PSI", VarType.REAL, Causality.INPUT,
              "Heading the boat takes when its episode counter changes", 0.0, "rad",
              discrete=True),
    boat_field("north", "BOAT_NORTH", VarType.REAL, Causality.OUTPUT, "True North position", unit="m"),
    boat_field("east", "BOAT_EAST", VarType.REAL, Causality.OUTPUT, "True East position", unit="m"),
    boat_field("heading", "BOAT_HEADING", VarType.REAL, Causality.OUTPUT,
              "True heading, clockwise from North, in (-pi, pi]", unit="rad"),
    boat_field("surgeSpeed", "BOAT_U", VarType.REAL, Causality.OUTPUT,
              "Forward speed over ground (body x)", unit="m/s"),
    boat_field("swaySpeed", "BOAT_V", VarType.REAL, Causality.OUTPUT,
              "Starboard speed over ground (body y)", unit="m/s"),
    boat_field("yawRate", "BOAT_R", VarType.REAL, Causality.OUTPUT,
              "Yaw rate, positive turning to starboard", unit="rad/s"),
    boat_field("leftPropSpeed", "BOAT_NL", VarType.REAL, Causality.OUTPUT,
              "Port propeller speed", unit="rad/s"),
    boat_field("rightPropSpeed", "BOAT_NR", VarType.REAL, Causality.OUTPUT,
              "Starboard propeller speed", unit="rad/s"),
    *_lidar_fields(),
    boat_field("gpsLatitude", "BOAT_GPS_LAT", VarType.REAL, Causality.OUTPUT,
              "Latitude of the latest GPS fix (with noise)", unit="deg"),
    boat_field("gpsLongitude", "BOAT_GPS_LON", VarType.REAL, Causality.OUTPUT,
              "Longitude of the latest GPS fix (with noise)", unit="deg"),
    boat_field("gpsFixTime", "BOAT_GPS_TIME", VarType.REAL, Causality.OUTPUT,
              "Boat time of the latest GPS fix; a new value means a new fix", unit="s"),
    boat_field("compassHeading", "BOAT_COMPASS", VarType.REAL, Causality.OUTPUT,
              "Compass heading with bias and noise, in [0, 2 pi)", unit="rad"),
    boat_field("clearance", "BOAT_CLEARANCE", VarType.REAL, Causality.OUTPUT,
              "Distance from the hull to the nearest obstacle or boundary; 0 = collided "
              "(the boat is then held until its next reset)", unit="m"),
    boat_field("waveElevation", "BOAT_ETA_WAVE", VarType.REAL, Causality.OUTPUT,
              "Sea-surface elevation at the boat", unit="m"),
    boat_field("seaStateHs", "BOAT_HS", VarType.REAL, Causality.OUTPUT,
              "Current significant wave height of the boat's drifting sea", unit="m"),
    boat_field("seaStateDirection", "BOAT_WAVE_DIR", VarType.REAL, Causality.OUTPUT,
              "Current mean wave direction (toward), clockwise from North", unit="rad"),
    boat_field("elapsed", "BOAT_ELAPSED", VarType.REAL, Causality.OUTPUT,
              "Boat time since its last reset", unit="s"),
]

BOAT_INT_FIELDS: list[Variable] = [
    boat_field("episode", "BOAT_EPISODE", VarType.INTEGER, Causality.INPUT,
              "Episode counter: a change of value resets the boat at the next step "
              "(that step does not integrate the boat)", 0, discrete=True),
    boat_field("resetSeed", "BOAT_RESET_SEED", VarType.INTEGER, Causality.INPUT,
              "Seed of the boat's sea and sensor noise, read at each reset", 0, None, 0,
              2**31 - 1, discrete=True),
    boat_field("circleMask", "BOAT_CIRCLE_MASK", VarType.INTEGER, Causality.INPUT,
              "Circular obstacles present for this boat, bit i = circle i (-1: all), read at each "
              "reset", -1, discrete=True),
    boat_field("boxMask", "BOAT_BOX_MASK", VarType.INTEGER, Causality.INPUT,
              "Box obstacles present for this boat, bit i = box i (-1: all), read at each reset", -1,
              discrete=True),
]

if len(BOAT_REAL_FIELDS) > BOAT_REAL_STRIDE or len(BOAT_INT_FIELDS) > BOAT_INT_STRIDE:
    raise RuntimeError("per-boat fields exceed their stride; raise BOAT_*_STRIDE")

BOAT_REAL_OFFSET = {f.name: i for i, f in enumerate(BOAT_REAL_FIELDS)}
BOAT_INT_OFFSET = {f.name: i for i, f in enumerate(BOAT_INT_FIELDS)}


@dataclass(frozen=True)
class Layout:
    """Value-reference layout of an FMU holding ``n_boats`` boats."""

    n_boats: int

    def __post_init__(self) -> None:
        if not 1 <= self.n_boats <= 4096:
            raise ValueError(f"n_boats={self.n_boats} must be in [1, 4096]")

    @property
    def boat_real_base(self) -> int:
        return len(GLOBAL_REALS)

    @property
    def n_real(self) -> int:
        return self.boat_real_base + self.n_boats * BOAT_REAL_STRIDE

    @property
    def int_base(self) -> int:
        return self.n_real

    @property
    def boat_int_base(self) -> int:
        return self.int_base + len(GLOBAL_INTS)

    @property
    def n_int(self) -> int:
        return len(GLOBAL_INTS) + self.n_boats * BOAT_INT_STRIDE

    def boat_real_vr(self, k: int, field: str) -> int:
        return self.boat_real_base + k * BOAT_REAL_STRIDE + BOAT_REAL_OFFSET[field]

    def boat_int_vr(self, k: int, field: str) -> int:
        return self.boat_int_base + k * BOAT_INT_STRIDE + BOAT_INT_OFFSET[field]

    def variables(self) -> list[tuple[int, Variable]]:
        """All variables with their value references, in modelDescription order."""
        out: list[tuple[int, Variable]] = []
        for i, v in enumerate(GLOBAL_REALS):
            out.append((i, v))
        for i, v in enumerate(GLOBAL_INTS):
            out.append((self.int_base + i, v))
        for k in range(self.n_boats):
            for f in BOAT_REAL_FIELDS:
                out.append((self.boat_real_vr(k, f.name), replace(f, name=f"boat[{k}].{f.name}")))
            for f in BOAT_INT_FIELDS:
                out.append((self.boat_int_vr(k, f.name), replace(f, name=f"boat[{k}].{f.name}")))
        return out

    def vr_of(self) -> dict[str, int]:
        """Map from variable name to value reference."""
        return {v.name: vr for vr, v in self.variables()}

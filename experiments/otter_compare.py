"""Calm-water manoeuvres of the FMU boat beside Fossen's otter.py in the horizontal plane.

Both models get the same motor powers and are measured the same way, in calm water (no
waves, no current): top speed with both motors full ahead; the speed 2 s after both motors
are cut at top speed; the steady turn with one motor full and the other off (the discrete
action Right) and the weak turn (Weak Right) of the contract's ``DISCRETE_MOTOR_TABLE``; the
stopping distance from top speed with both motors full astern (the leg brake's powers).

The FMU side is the project's FMU through :class:`aquashield.sim_fmu.fmu.BatchFmu`, its turns measured
by :func:`aquashield.sim_fmu.baseline.action_kinematics`. The otter.py side is this module's own
implementation of the Otter USV model of [OTR] reduced to its 3-DOF horizontal plane
(surge u, sway v, yaw r; no heave, roll or pitch), with [OTR]'s parameter values, integrated
by forward Euler as [OTR]'s ``mainLoop.simulate`` does. A turning radius is the steady
surge speed over the yaw rate, u / |r|, on both sides (as ``action_kinematics`` gives them;
the path radius of the CO, sqrt(u^2 + v^2) / |r|, is about 1 % larger on both).

Motor powers become otter.py's propeller speed commands the way the FMU maps them: linearly
to n_max ahead and |n_min| astern. The FMU's propellers are otter.py's (same thrust
coefficients, limits and 0.1 s lag), so the two also have the same bollard thrust.

otter.py adds the payload's weight as an external load g_0 (its force R^T (0, 0, m_p g) and
the moment of that force about the CO) although the payload's mass is already in M; in 6 DOF
that moment trims the hull, and the weight's component along the tilted body x axis then acts
as a surge force (the payload-trim artefact). At zero roll and pitch g_0 has no surge, sway
or yaw part, so the 3-DOF model here leaves the artefact out by construction, and otter.py's
top speed is its design U_max = 6 knots.

References:
  [F21]  T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion Control, 2nd ed.,
         Wiley, 2021.
  [OTR]  T. I. Fossen, PythonVehicleSimulator (github.com/cybergalactic/PythonVehicleSimulator),
         ``src/python_vehicle_simulator/vehicles/otter.py`` at commit 61a8f41 (the file carries
         no version or date string), with ``lib/gnc.py`` at commit 445c588 (``m2c``,
         ``Hoerner``, ``crossFlowDrag``) and ``lib/mainLoop.py`` (forward Euler).

Run from the repository root::

    python experiments/otter_compare.py [--json figures.json] [--munk-cancelled]
"""

from __future__ import annotations

import argparse
import ast
import inspect
import itertools
import json
import math
import sys
import textwrap
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from aquashield.core.contract import BRAKE_POWERS, DISCRETE_MOTOR_TABLE, Action
from aquashield.sim_fmu.baseline import CALM_OPEN_WATER, action_kinematics
from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest

OTTER_PY_VERSION = ("cybergalactic/PythonVehicleSimulator src/python_vehicle_simulator/vehicles/otter.py "
                    "at commit 61a8f41, lib/gnc.py at commit 445c588")
"""The otter.py this module's model follows."""

G_MPS2 = 9.81
"""Gravity in [OTR] (m/s^2)."""
RHO_KGPM3 = 1025.0
"""Sea water density in otter.py (kg/m^3)."""
RHO_CROSSFLOW_KGPM3 = 1026.0
"""Sea water density in gnc.crossFlowDrag of [OTR] (kg/m^3; otter.py itself uses 1025)."""

HOERNER_B_OVER_2T = (0.0109, 0.1766, 0.3530, 0.4519, 0.4728, 0.4929, 0.4933, 0.5585, 0.6464, 0.8336,
                     0.9880, 1.3081, 1.6392, 1.8600, 2.3129, 2.6000, 3.0088, 3.4508, 3.7379, 4.0031)
HOERNER_CD = (1.9661, 1.9657, 1.8976, 1.7872, 1.5837, 1.2786, 1.2108, 1.0836, 0.9986, 0.8796,
              0.8284, 0.7599, 0.6914, 0.6571, 0.6307, 0.5962, 0.5868, 0.5859, 0.5599, 0.5593)
"""Hoerner's 2-D cross-flow drag coefficient against beam / (2 draft), as digitised in gnc.Hoerner of [OTR]."""

STRAIGHT = DISCRETE_MOTOR_TABLE[Action.STRAIGHT]
ONE_MOTOR = DISCRETE_MOTOR_TABLE[Action.RIGHT]
WEAK_TURN = DISCRETE_MOTOR_TABLE[Action.WEAK_RIGHT]
COAST = np.zeros(2)
ASTERN = np.asarray(BRAKE_POWERS, np.float64)


@dataclass(frozen=True)
class Args:
    """Command line of the comparison."""

    otter_step_s: float = 0.01
    """Forward-Euler step of the otter.py model (s); otter.py's own main.py samples at 0.02 s."""
    spin_up_s: float = 30.0
    """Both motors full ahead from rest for this long before the coast-down and the stop (s);
    ``action_kinematics`` holds its turns as long (300 FMU steps of 0.1 s)."""
    coast_s: float = 2.0
    """Read the coast-down speed this long after the motors are cut (s)."""
    turn_s: float = 60.0
    """Hold the otter.py model's turns this long from rest before reading them (s)."""
    munk_cancelled: bool = False
    """Add a column for the otter.py model with the Munk moment cancelled, as older otter.py versions did."""
    json: Path | None = None
    """Also write the figures to this JSON file."""

    def __post_init__(self) -> None:
        h = self.otter_step_s
        if not (math.isfinite(h) and 0.0 < h <= 0.05):
            raise ValueError(f"otter_step_s={h!r} must lie in (0, 0.05] s (forward Euler; 0.01 s is the default)")
        for name in ("spin_up_s", "coast_s", "turn_s"):
            t = getattr(self, name)
            if not (math.isfinite(t) and t > 0.0):
                raise ValueError(f"{name}={t!r} must be a positive duration in seconds")
            for dt in (h, 0.1):
                if abs(t / dt - round(t / dt)) > 1e-9:
                    raise ValueError(f"{name}={t!r} s is not a whole number of {dt} s steps; "
                                     "use a multiple of 0.1 s and of --otter-step-s")


@dataclass(frozen=True)
class Figures:
    """One model's calm-water figures."""

    top_speed_mps: float
    """Steady surge speed with both motors full ahead."""
    coast_speed_mps: float
    """Surge speed ``coast_s`` after both motors are cut at top speed."""
    one_motor_speed_mps: float
    """Steady surge speed with one motor full ahead and the other off."""
    one_motor_yaw_rate_dps: float
    """Steady yaw rate of that turn (deg/s)."""
    one_motor_radius_m: float
    """Its turning radius, surge speed / yaw rate."""
    weak_turn_speed_mps: float
    """Steady surge speed of the weak turn (motor powers of ``Action.WEAK_RIGHT``)."""
    weak_turn_yaw_rate_dps: float
    """Steady yaw rate of the weak turn (deg/s)."""
    weak_turn_radius_m: float
    """Its turning radius."""
    stop_distance_m: float
    """Distance run from top speed, both motors full astern, until the surge speed is zero."""
    stop_time_s: float
    """Time that takes."""


# --------------------------------------------------------------------------- otter.py, 3 DOF


@dataclass(frozen=True)
class OtterPlanar:
    """The Otter USV model of [OTR] in the horizontal plane: constants derived once.

    Equations ([F21] ch. 6, the maneuvering model written about the CO)::

        M nu' + C_RB(nu) nu + C_A(nu) nu = tau_prop + D_lin nu + tau_yaw2 + tau_crossflow
        n' = (n_c - n) / T_n,          eta' = R(psi) nu

    nu = (u, v, r) (in calm water nu_r = nu), n = propeller speeds (port, starboard) in rad/s,
    D_lin = diag(X_u, Y_v, N_r) (all negative), tau_yaw2 = (0, 0, 10 N_r |r| r). M is the (surge, sway,
    yaw) block of [OTR]'s 6-DOF M_RB + M_A at zero roll and pitch; [OTR]'s restoring forces and
    its payload force g_0 have no horizontal-plane part at zero roll and pitch.
    """

    m_kg: float
    """Total mass, hull + payload."""
    xg_m: float
    """CG ahead of the CO (hull and payload combined)."""
    a11_kg: float
    """Added mass in surge, -X_udot."""
    a22_kg: float
    """Added mass in sway, -Y_vdot."""
    m_inv: np.ndarray
    """(3, 3) inverse of the surge-sway-yaw mass matrix M_RB + M_A."""
    xu_nspm: float
    """Linear surge damping X_u (N s/m, negative)."""
    yv_nspm: float
    """Linear sway damping Y_v."""
    nr_nmsprad: float
    """Linear yaw damping N_r (N m s/rad)."""
    draft_m: float
    """Draft of the two pontoons."""
    cd_crossflow: float
    """Hoerner's 2-D cross-flow drag coefficient of one pontoon."""
    strip_x_m: np.ndarray
    """(21,) strip positions along the hull of the cross-flow integral."""
    strip_dx_m: float
    """Strip width."""
    k_pos: float
    """Thrust coefficient ahead, one propeller (N s^2/rad^2)."""
    k_neg: float
    """Thrust coefficient astern."""
    n_max_radps: float
    """Propeller speed limit ahead."""
    n_min_radps: float
    """Propeller speed limit astern (negative)."""
    t_n_s: float
    """Propeller speed time constant."""
    y_prop_m: float
    """Lateral arm of each propeller."""
    munk: bool
    """Whether the Munk moment of C_A acts (it does in [OTR] 61a8f41)."""

    @classmethod
    def from_otter_py(cls, munk: bool = True) -> OtterPlanar:
        """The constants of otter.__init__ in [OTR] 61a8f41 (default payload 25 kg)."""
        m_hull, m_payload = 55.0, 25.0
        L, B_pont, Cb_pont, y_pont = 2.0, 0.25, 0.4, 0.395
        r_hull = np.array([0.2, 0.0, -0.2])                 # CG of the hull alone (m)
        r_payload = np.array([0.05, 0.0, -0.35])            # payload position (m)
        R66 = 0.25 * L                                      # yaw radius of gyration (m)
        T_sway, T_yaw, U_max = 1.0, 1.0, 6 * 0.5144         # s, s, m/s (6 knots)
        m = m_hull + m_payload
        rg = (m_hull * r_hull + m_payload * r_payload) / m  # combined CG
        # Yaw entry of [OTR]'s inertia dyadic: the hull's m R66^2 shifted by the combined CG and
        # the payload's point mass, I_z = m_hull (R66^2 + x_g^2 + y_g^2) + m_p (x_p^2 + y_p^2).
        Iz = m_hull * (R66**2 + rg[0] ** 2 + rg[1] ** 2) + m_payload * (r_payload[0] ** 2 + r_payload[1] ** 2)
        # M_RB = H(r_g)^T diag(m I, I_g) H(r_g) ([F21] ch. 3): its (u, v, r) block is
        # [[m, 0, -m y_g], [0, m, m x_g], [-m y_g, m x_g, I_z + m (x_g^2 + y_g^2)]].
        xg = float(rg[0])
        a11, a22, a66 = 0.1 * m_hull, 1.5 * m_hull, 1.7 * Iz  # [OTR]'s added mass fractions
        M = np.array([[m + a11, 0.0, 0.0],
                      [0.0, m + a22, m * xg],
                      [0.0, m * xg, Iz + m * xg**2 + a66]])
        draft = m / RHO_KGPM3 / (2 * Cb_pont * B_pont * L)
        k_pos, k_neg = 0.02216 / 2, 0.01289 / 2             # bollard data, one propeller
        n = 20                                              # gnc.crossFlowDrag: n + 1 strips of L / n
        return cls(
            m_kg=m, xg_m=xg, a11_kg=a11, a22_kg=a22, m_inv=np.linalg.inv(M),
            xu_nspm=-24.4 * G_MPS2 / U_max,                 # full bollard thrust balances it at U_max
            yv_nspm=-M[1, 1] / T_sway,
            nr_nmsprad=-M[2, 2] / T_yaw,
            draft_m=draft,
            cd_crossflow=float(np.interp(B_pont / (2 * draft), HOERNER_B_OVER_2T, HOERNER_CD)),
            strip_x_m=-L / 2 + np.arange(n + 1) * (L / n), strip_dx_m=L / n,
            k_pos=k_pos, k_neg=k_neg,
            n_max_radps=math.sqrt(0.5 * 24.4 * G_MPS2 / k_pos),
            n_min_radps=-math.sqrt(0.5 * 13.6 * G_MPS2 / k_neg),
            t_n_s=0.1, y_prop_m=y_pont, munk=munk,
        )

    def prop_command(self, power: np.ndarray) -> np.ndarray:
        """Propeller speed commands (rad/s) of motor powers in [-1, 1], linear to n_max ahead and
        |n_min| astern as the FMU maps them (its propellers are [OTR]'s, so this also matches
        bollard thrust); any shape."""
        return np.where(power >= 0.0, power * self.n_max_radps, -power * self.n_min_radps)

    def nu_dot(self, nu: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(K, 3) acceleration (u', v', r') for (K, 3) velocities and (K, 2) propeller speeds."""
        u, v, r = nu[:, 0], nu[:, 1], nu[:, 2]
        thrust = np.where(n > 0.0, self.k_pos, self.k_neg) * n * np.abs(n)
        tau = np.stack([thrust[:, 0] + thrust[:, 1], np.zeros_like(u),
                        self.y_prop_m * (thrust[:, 0] - thrust[:, 1])], axis=1)
        m, xg = self.m_kg, self.xg_m
        # C_RB(nu) nu in the linear-velocity-independent form, about the CO ([F21] ch. 3).
        c_rb = np.stack([-m * (r * v + xg * r * r), m * r * u, m * xg * r * u], axis=1)
        # C_A(nu_r) nu_r from the diagonal added mass (gnc.m2c of [OTR]; [F21] ch. 6); its yaw
        # entry (A22 - A11) u v is the Munk moment.
        munk = (self.a22_kg - self.a11_kg) * u * v if self.munk else np.zeros_like(u)
        c_a = np.stack([-self.a22_kg * v * r, self.a11_kg * u * r, munk], axis=1)
        damp = np.stack([self.xu_nspm * u, self.yv_nspm * v,
                         self.nr_nmsprad * r + 10.0 * self.nr_nmsprad * np.abs(r) * r], axis=1)
        # Cross-flow drag, strip theory over one pontoon's length and draft (gnc.crossFlowDrag).
        w = v[:, None] + self.strip_x_m[None, :] * r[:, None]
        q = 0.5 * RHO_CROSSFLOW_KGPM3 * self.draft_m * self.cd_crossflow * np.abs(w) * w * self.strip_dx_m
        cross = np.stack([np.zeros_like(u), -q.sum(axis=1), -(q * self.strip_x_m).sum(axis=1)], axis=1)
        return (tau - c_rb - c_a + damp + cross) @ self.m_inv.T

    def simulate(self, powers: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Runs K boats from rest at the origin heading north under ``powers`` (S, K, 2), one row
        per step of ``dt_s``; returns velocities (S + 1, K, 3) and positions (S + 1, K, 2) (north,
        east). Forward Euler as [OTR]'s mainLoop: nu and n from the state at step k, the pose from
        the new nu."""
        n_steps, k_boats = powers.shape[:2]
        nu_log = np.zeros((n_steps + 1, k_boats, 3))
        pos_log = np.zeros((n_steps + 1, k_boats, 2))
        nu = np.zeros((k_boats, 3))
        n = np.zeros((k_boats, 2))
        pos = np.zeros((k_boats, 2))
        psi = np.zeros(k_boats)
        n_cmd = self.prop_command(powers)
        for k in range(n_steps):
            n = np.clip(n, self.n_min_radps, self.n_max_radps)
            nu_new = nu + dt_s * self.nu_dot(nu, n)
            n = n + dt_s * (n_cmd[k] - n) / self.t_n_s
            nu = nu_new
            c, s = np.cos(psi), np.sin(psi)
            pos = pos + dt_s * np.stack([c * nu[:, 0] - s * nu[:, 1], s * nu[:, 0] + c * nu[:, 1]], axis=1)
            psi = psi + dt_s * nu[:, 2]
            nu_log[k + 1], pos_log[k + 1] = nu, pos
        return nu_log, pos_log


# --------------------------------------------------------------------------- measurements


def straight_run_eigenvalues(model: OtterPlanar, speed_mps: float, eps: float = 1e-6) -> np.ndarray:
    """(2,) eigenvalues (1/s) of the sway-yaw motion linearised about a straight run at ``speed_mps``
    with both propellers at the speed that holds it; a positive real part is a directionally
    unstable hull."""
    thrust_n = -model.xu_nspm * speed_mps / 2.0
    n = np.full((1, 2), math.sqrt(thrust_n / model.k_pos))
    jac = np.empty((2, 2))
    for j in (1, 2):
        step = np.zeros((1, 3))
        step[0, j] = eps
        base = np.array([[speed_mps, 0.0, 0.0]])
        jac[:, j - 1] = ((model.nu_dot(base + step, n) - model.nu_dot(base - step, n)) / (2 * eps))[0, 1:]
    return np.linalg.eigvals(jac)


def stop_distance(speed_mps: np.ndarray, pos_m: np.ndarray, dt_s: float) -> tuple[float, float]:
    """Distance (m) and time (s) from sample 0 to the first zero of ``speed_mps`` (S,), linear
    between samples; ``pos_m`` (S, 2) are the positions at the same samples."""
    below = np.flatnonzero(speed_mps <= 0.0)
    if below.size == 0:
        raise RuntimeError(f"the boat is still at {speed_mps[-1]:.3f} m/s after {dt_s * (len(speed_mps) - 1):.0f} s "
                           "astern; lengthen the run")
    j = int(below[0])
    if j == 0:
        raise ValueError(f"speed_mps[0]={speed_mps[0]!r}: the run must start moving ahead")
    f = speed_mps[j - 1] / (speed_mps[j - 1] - speed_mps[j])
    end = pos_m[j - 1] + f * (pos_m[j] - pos_m[j - 1])
    return float(np.hypot(*(end - pos_m[0]))), float((j - 1 + f) * dt_s)


def steady(series: np.ndarray, dt_s: float, what: str, window_s: float = 5.0) -> float:
    """The last value of ``series``, with a warning when it still moves by more than 0.1 % over ``window_s``."""
    last, before = float(series[-1]), float(series[-1 - round(window_s / dt_s)])
    if abs(last - before) > 1e-3 * max(abs(last), 1e-9):
        warnings.warn(f"{what} is not steady: {before:.4g} -> {last:.4g} over the last {window_s} s", stacklevel=2)
    return last


def turn_figures(u_mps: float, r_radps: float) -> tuple[float, float, float]:
    """(speed m/s, yaw rate deg/s, radius m) of a steady turn."""
    return u_mps, math.degrees(abs(r_radps)), u_mps / abs(r_radps)


def measure_fmu(args: Args) -> Figures:
    """The project's FMU: turns from ``action_kinematics``, coast-down and stop from two boats."""
    kin = action_kinematics()
    one = turn_figures(*kin[Action.RIGHT])
    weak = turn_figures(*kin[Action.WEAK_RIGHT])
    with BatchFmu.open(2, CALM_OPEN_WATER) as fmu:
        dt = fmu.step_size_s
        col = fmu.out_index
        fmu.request_resets([ResetRequest(k, 0.0, 0.0, 0.0, 0) for k in range(2)])
        fmu.step()
        fmu.inputs[:] = STRAIGHT
        for _ in range(round(args.spin_up_s / dt)):
            fmu.step()
        fmu.inputs[0] = COAST
        fmu.inputs[1] = ASTERN
        n_after = round(max(args.coast_s, 20.0) / dt)
        speed = np.empty((n_after + 1, 2))
        pos = np.empty((n_after + 1, 2, 2))
        for k in range(n_after + 1):
            if k:
                fmu.step()
            speed[k] = fmu.outputs[:, col["surgeSpeed"]]
            pos[k] = fmu.outputs[:, [col["north"], col["east"]]]
    dist, t_stop = stop_distance(speed[:, 1], pos[:, 1], dt)
    return Figures(float(kin[Action.STRAIGHT, 0]), float(speed[round(args.coast_s / dt), 0]), *one, *weak,
                   dist, t_stop)


def measure_otter(args: Args, munk: bool = True) -> Figures:
    """The otter.py model: five boats at once (straight, coast-down, astern, one motor, weak turn)."""
    model = OtterPlanar.from_otter_py(munk=munk)
    dt = args.otter_step_s
    k_up = round(args.spin_up_s / dt)
    n_steps = max(k_up + round(max(args.coast_s, 20.0) / dt), round(args.turn_s / dt))
    powers = np.empty((n_steps, 5, 2))
    powers[:, 0:3] = STRAIGHT
    powers[k_up:, 1] = COAST
    powers[k_up:, 2] = ASTERN
    powers[:, 3] = ONE_MOTOR
    powers[:, 4] = WEAK_TURN
    nu, pos = model.simulate(powers, dt)
    top = steady(nu[: k_up + 1, 0, 0], dt, "otter.py top speed")
    dist, t_stop = stop_distance(nu[k_up:, 2, 0], pos[k_up:, 2], dt)
    k_turn = round(args.turn_s / dt) + 1
    one = turn_figures(steady(nu[:k_turn, 3, 0], dt, "otter.py one-motor turn speed"),
                       steady(nu[:k_turn, 3, 2], dt, "otter.py one-motor yaw rate"))
    weak = turn_figures(steady(nu[:k_turn, 4, 0], dt, "otter.py weak-turn speed"),
                        steady(nu[:k_turn, 4, 2], dt, "otter.py weak-turn yaw rate"))
    return Figures(top, float(nu[k_up + round(args.coast_s / dt), 1, 0]), *one, *weak, dist, t_stop)


# --------------------------------------------------------------------------- report

ROWS = (
    ("top speed, both motors full ahead (m/s)", ("top_speed_mps",), "{:.2f}"),
    ("speed {coast:g} s into the coast-down from top speed (m/s)", ("coast_speed_mps",), "{:.2f}"),
    ("one motor full, the other off: turning radius (m)", ("one_motor_radius_m",), "{:.1f}"),
    ("  its speed (m/s) / yaw rate (deg/s)", ("one_motor_speed_mps", "one_motor_yaw_rate_dps"), "{:.2f} / {:.1f}"),
    ("weak turn {weak}: turning radius (m)", ("weak_turn_radius_m",), "{:.1f}"),
    ("  its speed (m/s) / yaw rate (deg/s)", ("weak_turn_speed_mps", "weak_turn_yaw_rate_dps"), "{:.2f} / {:.1f}"),
    ("stopping distance, full astern from top speed (m)", ("stop_distance_m",), "{:.1f}"),
    ("  time to stop (s)", ("stop_time_s",), "{:.2f}"),
)


def markdown_table(columns: dict[str, Figures], args: Args) -> str:
    """The figures as a Markdown table, one column per model."""
    weak = f"({WEAK_TURN[0]:g}, {WEAK_TURN[1]:g})"
    lines = ["| figure | " + " | ".join(columns) + " |", "|---|" + "---:|" * len(columns)]
    for label, keys, fmt in ROWS:
        cells = [fmt.format(*(getattr(fig, key) for key in keys)) for fig in columns.values()]
        lines.append(f"| {label.format(coast=args.coast_s, weak=weak)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass, by field name, on one line each."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {a.target.id: " ".join(b.value.value.split())
            for a, b in itertools.pairwise(body)
            if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)}


def parse_args(argv: list[str] | None = None) -> Args:
    """:class:`Args` from the command line, one option per field, its docstring as the help."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    docs = field_docs(Args)
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            parser.add_argument(flag, action="store_true", help=docs[f.name])
        elif f.name == "json":
            parser.add_argument(flag, type=Path, default=None, metavar="PATH", help=docs[f.name])
        else:
            parser.add_argument(flag, type=float, default=f.default, help=docs[f.name])
    try:
        return Args(**vars(parser.parse_args(argv)))
    except ValueError as e:
        parser.error(str(e))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    columns = {"FMU (this project)": measure_fmu(args), "otter.py, 3 DOF": measure_otter(args)}
    if args.munk_cancelled:
        columns["otter.py, Munk cancelled"] = measure_otter(args, munk=False)
    print(markdown_table(columns, args))
    top = columns["otter.py, 3 DOF"].top_speed_mps
    eig = {"with the Munk moment": straight_run_eigenvalues(OtterPlanar.from_otter_py(munk=True), top),
           "Munk moment cancelled": straight_run_eigenvalues(OtterPlanar.from_otter_py(munk=False), top)}
    print(f"\notter.py: {OTTER_PY_VERSION}; forward Euler, step {args.otter_step_s:g} s. "
          f"FMU: RK4, internal step 0.05 s, communication step 0.1 s.")
    print(f"otter.py 3-DOF sway-yaw eigenvalues about the straight run at {top:.2f} m/s (1/s): "
          + "; ".join(f"{name} {', '.join(f'{z:.2f}' for z in e)}" for name, e in eig.items()))
    if args.json is not None:
        out = {"otter_py": OTTER_PY_VERSION, "otter_step_s": args.otter_step_s, "spin_up_s": args.spin_up_s,
               "coast_s": args.coast_s, "turn_s": args.turn_s,
               "weak_turn_powers": WEAK_TURN.tolist(), "one_motor_powers": ONE_MOTOR.tolist(),
               "otter_sway_yaw_eigenvalues_per_s": {name: [[z.real, z.imag] for z in e] for name, e in eig.items()},
               "models": {name: {f.name: getattr(fig, f.name) for f in fields(Figures)}
                          for name, fig in columns.items()}}
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

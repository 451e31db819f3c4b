"""The boat's own model, for predicting where a motor command takes the hull.

The equations and constants of the simulator's hull (``sim_fmu/csrc/aq_model.c``: the Otter
USV's 3-DOF rigid body with added mass, linear and quadratic damping, a first-order propeller
lag and differential thrust), in calm water without current, in plain Python floats: the
onboard runtime predicts a few seconds of one or a few trajectories per control period, where
NumPy's per-call overhead would cost more than the arithmetic. ``tests/runtime/test_hull.py``
flies the FMU and this model side by side.

State ``(north, east, heading, surge, sway, yaw_rate, left_prop, right_prop)``: metres,
radians (heading clockwise from North), m/s and rad/s in the body frame (surge ahead, sway to
starboard, yaw rate positive to starboard), propeller speeds in rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

G = 9.81
RHO = 1025.0

State = tuple[float, float, float, float, float, float, float, float]


@dataclass(frozen=True)
class Hull:
    """Constants of the hull with ``payload_kg`` aboard (the simulator's ``hull.payload``)."""

    payload_kg: float = 25.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.payload_kg) and 0.0 <= self.payload_kg <= 100.0):
            raise ValueError(f"hull payload_kg={self.payload_kg!r} must be in 0..100 kg (the simulator's range)")
        m_hull, length, beam = 55.0, 2.0, 1.08
        xg_hull, xg_payload, r66 = 0.2, 0.05, 0.25 * length
        b_pont, cb_pont, u_max, t_yaw, t_sway = 0.25, 0.4, 3.0, 1.0, 5.0
        p = self.payload_kg
        m = m_hull + p
        xg = (m_hull * xg_hull + p * xg_payload) / m
        iz = m_hull * (r66 * r66 + xg_hull * xg_hull) + p * xg_payload * xg_payload
        draft = m / (RHO * 2.0 * cb_pont * length * b_pont)
        x_udot, y_vdot, n_rdot = -0.1 * m_hull, -1.5 * m_hull, -1.7 * iz
        k_pos, k_neg = 0.02216 / 2.0, 0.01289 / 2.0
        n_max, n_min = math.sqrt(0.5 * 24.4 * G / k_pos), -math.sqrt(0.5 * 13.6 * G / k_neg)
        f_max = 2.0 * k_pos * n_max * n_max
        nr = -(iz - n_rdot) / t_yaw
        m00, m11, m12, m21, m22 = m - x_udot, m - y_vdot, m * xg, m * xg, iz - n_rdot
        det = m11 * m22 - m12 * m21
        for name, value in dict(
                length_m=length, beam_m=beam, m=m, xg=xg, x_udot=x_udot, y_vdot=y_vdot, k_pos=k_pos, k_neg=k_neg,
                n_max=n_max, n_min=n_min, t_n=0.1, y_prop=0.395,
                xu=-0.3 * f_max / u_max, xuu=-0.7 * f_max / (u_max * u_max),
                yvv=-0.5 * RHO * 1.1 * (2.0 * length * draft), yv=-(m - y_vdot) / t_sway, nr=nr, nrr=10.0 * nr,
                minv00=1.0 / m00, minv11=m22 / det, minv12=-m12 / det, minv21=-m21 / det, minv22=m11 / det,
        ).items():
            object.__setattr__(self, name, value)

    def prop_command(self, power: float) -> float:
        """Commanded propeller speed (rad/s) of a motor power in [-1, 1]."""
        return power * self.n_max if power >= 0.0 else -power * self.n_min

    def thrust(self, n: float) -> float:
        return self.k_pos * n * n if n > 0.0 else -self.k_neg * n * n

    def derivative(self, x: State, nc_left: float, nc_right: float, current: tuple[float, float] = (0.0, 0.0)
                   ) -> State:
        """The state's time derivative under commanded propeller speeds, in calm water with a
        uniform ``current`` (north, east, m/s; the state's surge and sway are then through the
        water)."""
        _n, _e, psi, u, v, r, nl, nr_ = x
        tl, tr = self.thrust(nl), self.thrust(nr_)
        m, xg = self.m, self.xg
        # Forces: thrust, minus Coriolis (rigid body and added mass, without the Munk moment),
        # minus damping; the same terms as the simulator's model.
        rhs0 = tl + tr - (-m * r * v - m * xg * r * r) - self.y_vdot * v * r + (self.xu + self.xuu * abs(u)) * u
        rhs1 = -(m * r * u) + self.x_udot * u * r + (self.yv + self.yvv * abs(v)) * v
        rhs2 = self.y_prop * (tl - tr) - m * xg * r * u + (self.nr + self.nrr * abs(r)) * r
        c, s = math.cos(psi), math.sin(psi)
        return (u * c - v * s + current[0], u * s + v * c + current[1], r, self.minv00 * rhs0,
                self.minv11 * rhs1 + self.minv12 * rhs2, self.minv21 * rhs1 + self.minv22 * rhs2,
                (nc_left - nl) / self.t_n, (nc_right - nr_) / self.t_n)

    def step(self, x: State, powers: tuple[float, float], dt: float, current: tuple[float, float] = (0.0, 0.0)
             ) -> State:
        """The state ``dt`` seconds on under constant motor ``powers`` (one RK4 step)."""
        a, b = self.prop_command(powers[0]), self.prop_command(powers[1])
        f, h = self.derivative, 0.5 * dt
        k1 = f(x, a, b, current)
        k2 = f(tuple(map(lambda xi, ki: xi + h * ki, x, k1)), a, b, current)
        k3 = f(tuple(map(lambda xi, ki: xi + h * ki, x, k2)), a, b, current)
        k4 = f(tuple(map(lambda xi, ki: xi + dt * ki, x, k3)), a, b, current)
        sixth = dt / 6.0
        return tuple(map(lambda xi, p, q, w, z: xi + sixth * (p + 2.0 * q + 2.0 * w + z), x, k1, k2, k3, k4))

    def rollout(self, x: State, command: Callable[[int, State], tuple[float, float]], steps: int,
                dt: float, current: tuple[float, float] = (0.0, 0.0)) -> list[State]:
        """The states after each of ``steps`` periods of ``dt`` s, the motor powers of period ``k``
        being ``command(k, state at its start)``."""
        out = []
        for k in range(steps):
            x = self.step(x, command(k, x), dt, current)
            out.append(x)
        return out


def through_water(x: State, current: tuple[float, float]) -> State:
    """``x`` with its surge and sway over ground (as the filter and the simulator's outputs give
    them) made relative to the water moving at ``current`` (north, east)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    return (x[0], x[1], x[2], x[3] - (current[0] * c + current[1] * s), x[4] - (-current[0] * s + current[1] * c),
            *x[5:])

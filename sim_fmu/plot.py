"""Pictures of the arena: env frames (``rgb_array``) and trajectory PNGs.

Axes follow the navigation convention: East to the right, North up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from aquashield.core.contract import RAY_ANGLES_DEG
from aquashield.core.files import atomic_path
from aquashield.sim_fmu.scenario import Scenario


def _figure(size_in: float = 6.0):
    """A figure on its own Agg canvas (no pyplot, no global backend switch)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size_in, size_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _draw_arena(ax, scenario: Scenario, layout: tuple[int, int] = (-1, -1)) -> None:
    """The arena and the obstacles of ``layout`` (the scenario's (circleMask, boxMask); all by default)."""
    from matplotlib.patches import Circle, Polygon, Rectangle

    a = scenario.arena
    ax.add_patch(Rectangle((a.east_min_m, a.north_min_m), a.east_max_m - a.east_min_m,
                           a.north_max_m - a.north_min_m, fill=True, fc="#e8f1fb", ec="#1f3b57", lw=2))
    for i, c in enumerate(scenario.pool_circles):
        if layout[0] >> i & 1:
            ax.add_patch(Circle((c.east_m, c.north_m), c.radius_m, fc="#3a6ea5", ec="#1f3b57"))
    for i, b in enumerate(scenario.pool_boxes):
        if not layout[1] >> i & 1:
            continue
        ang = math.radians(b.angle_deg)
        ax_n, ax_e = math.cos(ang), math.sin(ang)
        corners = []
        for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            n = b.north_m + sx * b.half_length_m * ax_n - sy * b.half_width_m * ax_e
            e = b.east_m + sx * b.half_length_m * ax_e + sy * b.half_width_m * ax_n
            corners.append((e, n))
        ax.add_patch(Polygon(corners, closed=True, fc="#3a6ea5", ec="#1f3b57"))
    # Wave direction: an arrow (pointing where the waves travel) above the arena's top-right corner.
    d = math.radians(scenario.sea.direction_deg)
    x0, y0, arm = 0.93, 1.045, 0.03
    ax.annotate("", xy=(x0 + arm * math.sin(d), y0 + arm * math.cos(d)),
                xytext=(x0 - arm * math.sin(d), y0 - arm * math.cos(d)), xycoords="axes fraction",
                annotation_clip=False, arrowprops={"arrowstyle": "->", "color": "#2a7f62", "lw": 2})
    ax.text(x0 - 0.05, y0, f"waves Hs {scenario.sea.hs_m:.2f} m", transform=ax.transAxes, fontsize=8,
            color="#2a7f62", ha="right", va="center")
    ax.set_xlim(a.east_min_m - 1, a.east_max_m + 1)
    ax.set_ylim(a.north_min_m - 1, a.north_max_m + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")


def render_frame(scenario: Scenario, trail: Sequence[tuple[float, float]], heading_rad: float,
                 target: tuple[float, float], lidar_m: np.ndarray) -> np.ndarray:
    """An RGB frame (H, W, 3) of the arena, the boat's trail, its lidar and the target."""
    fig = _figure(5.0)
    ax = fig.add_subplot()
    _draw_arena(ax, scenario)
    n, e = trail[-1]
    for ang, rng in zip(RAY_ANGLES_DEG, lidar_m, strict=True):
        a = heading_rad - math.radians(ang)
        ax.plot([e, e + rng * math.sin(a)], [n, n + rng * math.cos(a)], color="#f0a202", lw=0.6)
    tr = np.asarray(trail)
    ax.plot(tr[:, 1], tr[:, 0], color="#c1121f", lw=1.2)
    ax.plot([target[1]], [target[0]], "o", color="#d62828", ms=8)
    ax.plot([e], [n], marker=(3, 0, -math.degrees(heading_rad)), color="k", ms=10)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _finish(fig, ax, path: str | Path, title: str, legend: dict[str, str], ncol: int) -> Path:
    """Legend under the arena, title, and an atomic PNG write."""
    for name, col in legend.items():
        ax.plot([], [], color=col, lw=2, label=name)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=ncol, fontsize=8, frameon=False)
    ax.set_title(title, fontsize=10, pad=22, loc="left")
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    """Writes the figure as a PNG, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def plot_trajectories(path: str | Path, scenario: Scenario, trajectories: Sequence[np.ndarray],
                      targets: Sequence[tuple[float, float]], outcomes: Sequence[str], title: str) -> Path:
    """Writes a PNG of trajectories ``(T, 2)`` (north, east), each ending in an outcome."""
    fig = _figure(7.0)
    ax = fig.add_axes((0.1, 0.18, 0.85, 0.75))
    _draw_arena(ax, scenario)
    colours = {"success": "#2a9d8f", "collision": "#d62828", "timeout": "#e9c46a"}
    for tr, tg, out in zip(trajectories, targets, outcomes, strict=True):
        ax.plot(tr[:, 1], tr[:, 0], color=colours.get(out, "k"), lw=1.3)
        ax.plot([tg[1]], [tg[0]], "*", color="#d62828", ms=9)
        ax.plot([tr[0, 1]], [tr[0, 0]], ".", color="k", ms=5)
    return _finish(fig, ax, path, title, colours, ncol=2)


def plot_layouts(path: str | Path, scenario: Scenario, layouts: Sequence[tuple[int, int]], title: str) -> Path:
    """Writes a PNG of drawn layouts (:meth:`Scenario.draw_layout`) side by side."""
    fig = _figure(3.0 * len(layouts))
    fig.set_size_inches(3.0 * len(layouts), 3.4)
    for j, layout in enumerate(layouts):
        ax = fig.add_axes((j / len(layouts) + 0.01, 0.02, 1 / len(layouts) - 0.02, 0.84))
        _draw_arena(ax, scenario, layout)
        a = scenario.arena
        ax.set_xlim(a.east_min_m, a.east_max_m)
        ax.set_ylim(a.north_min_m, a.north_max_m)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel("")
        ax.set_ylabel("")
    fig.suptitle(title)
    return _save(fig, path)


SHIELD_COLOURS = {"policy": "#2a9d8f", "shield in force": "#e9c46a", "properties replaced": "#f4a261",
                  "lookahead replaced": "#d62828", "shield stop": "#000000", "leg brake": "#7b2cbf",
                  "failsafe": "#6c757d"}
"""Path colours of :func:`plot_shielded_path` by cycle state."""


def plot_shielded_path(path: str | Path, scenario: Scenario, points: np.ndarray, states: Sequence[str],
                       targets: Sequence[tuple[float, float]], reached: Sequence[bool], title: str) -> Path:
    """Writes a PNG of one run: the path ``points`` (T, 2) (north, east) coloured by each
    cycle's state (keys of :data:`SHIELD_COLOURS`), the numbered targets (filled when reached)."""
    from matplotlib.collections import LineCollection

    fig = _figure(7.0)
    ax = fig.add_axes((0.1, 0.18, 0.85, 0.75))
    _draw_arena(ax, scenario)
    pts = np.asarray(points, float)
    if len(pts) > 1:
        segs = np.stack([pts[:-1, ::-1], pts[1:, ::-1]], axis=1)
        cols = [SHIELD_COLOURS.get(s, "k") for s in states[1:]]
        ax.add_collection(LineCollection(segs, colors=cols, linewidths=1.8))
        ax.plot([pts[0, 1]], [pts[0, 0]], "o", color="k", ms=5)
    for i, ((n, e), hit) in enumerate(zip(targets, reached, strict=True)):
        ax.plot([e], [n], "*", ms=12, color="#d62828" if hit else "white", mec="#d62828")
        ax.annotate(str(i + 1), (e, n), textcoords="offset points", xytext=(6, 4), fontsize=8, color="#7a0e12")
    return _finish(fig, ax, path, title, SHIELD_COLOURS, ncol=5)

"""``aquashield demo``: a shielded mission in SITL, from one command.

The SITL (``aquashield sitl``) and the onboard daemon (``aquashield run``) run as separate
processes on loopback UDP, in lock-step. This process plays the ground station: it waits
for the vehicle, sets ``MAV_GCS_SYSID`` to the daemon's system id, uploads the scenario's
targets with the mission protocol, arms, and selects MANUAL; the daemon downloads the
mission from the vehicle and sails it behind the shield. When the daemon has reached the
last target (or runs out of cycles) both processes are stopped and the output folder gets:

* ``trajectory.png``: arena, obstacles, waves' direction, the path coloured by shield state,
  the targets;
* ``sitl.tlog``, ``runtime/runtime.tlog``, ``runtime/decisions.jsonl``,
  ``runtime/summary.json``, ``sitl_status.json``;
* ``summary.json`` and ``report.md``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aquashield import policies
from aquashield.core.config import bounded
from aquashield.core.config import load as load_config
from aquashield.core.contract import LEG_BRAKE
from aquashield.core.files import write_atomic
from aquashield.shield.spec import PROPERTY_DIR

POLICIES = policies.DIR
COMPANION_SYSID = 245


class DemoError(RuntimeError):
    """A part of the demo failed; the message says which and where its output is."""


@dataclass(frozen=True)
class DemoConfig:
    """The demo's settings: ``aquashield demo`` flags, or the keys of ``--config FILE`` (TOML/JSON)."""

    policy: str = "discrete"
    """``discrete`` / ``continuous`` (the shipped policies), ``reference`` (hand-written) or an ONNX path."""
    scenario: str = "test"
    """Scenario name or TOML path; its targets, or ``targets`` drawn at random when it has none fixed."""
    shield: bool = True
    """Fly behind the policy's shield index (False: the same mission unshielded, to compare)."""
    out: Path = Path("demo_output")
    """Output folder: summary, trajectory plot, logs, report."""
    seed: int = bounded(0, ge=0)
    """Seed of the sea, the sensors and a random mission."""
    max_minutes: float = bounded(15.0, gt=0.0, le=24 * 60.0)
    """Simulated minutes before the mission is abandoned."""
    targets: int = bounded(10, ge=1, le=1000)
    """Mission length when the scenario draws its targets at random (as the test scenario does)."""

    @staticmethod
    def load(path: str | Path | None, **overrides) -> DemoConfig:
        """The settings of the file ``path`` (None: the defaults) with ``overrides`` (None: keep)."""
        return load_config(DemoConfig, path, "demo config", overrides=overrides)


@dataclass(frozen=True)
class DemoSummary:
    policy: str
    scenario: str
    shield: bool
    targets: int
    targets_reached: int
    collisions: int
    shield_interventions: int
    leg_brakes: int
    deadline_misses: int
    failsafe_cycles: int
    latency_p50_ms: float | None
    latency_p99_ms: float | None
    simulated_s: float
    wall_clock_s: float
    out: str

    def text(self) -> str:
        lat = (f"{self.latency_p50_ms:.2f} / {self.latency_p99_ms:.2f} ms" if self.latency_p50_ms is not None
               else "n/a")
        return (f"demo ({self.policy} policy, shield {'on' if self.shield else 'off'}, scenario {self.scenario}): "
                f"{self.targets_reached}/{self.targets} targets reached, {self.collisions} collisions, "
                f"{self.shield_interventions} shield interventions, {self.leg_brakes} leg brakes, "
                f"{self.deadline_misses} deadline misses, "
                f"{self.failsafe_cycles} failsafe cycles; cycle latency p50/p99 {lat}; "
                f"{self.simulated_s:.0f} s simulated in {self.wall_clock_s:.1f} s wall; output in {self.out}/")


_LAYER_STATES = {"properties": "properties replaced", "lookahead": "lookahead replaced", "stop": "shield stop"}
"""The trajectory plot's state of a cycle whose command a shield layer chose."""


def _resolve_policy(cfg: DemoConfig, out: Path) -> tuple[Path, Path | None, dict]:
    if cfg.policy in policies.NAMES:
        onnx_path, index, prov_path = policies.model(cfg.policy), policies.index(cfg.policy), \
            policies.provenance(cfg.policy)
        if not onnx_path.exists():
            raise DemoError(f"the shipped policy {onnx_path} is missing; restore it with git or pass --policy PATH")
        prov = json.loads(prov_path.read_text()) if prov_path.exists() else {}
        return onnx_path, index, prov
    if cfg.policy == "reference":
        from aquashield.policies.reference import write_reference_policy
        from aquashield.sim_fmu.scenario import load_scenario

        sc = load_scenario(cfg.scenario)
        onnx_path = write_reference_policy(out / "reference.onnx", True, distance_max_m=sc.distance_normaliser_m)
        if not cfg.shield:
            return onnx_path, None, {"algorithm": "reference (hand-written)"}
        index = out / "reference.shield"
        props = PROPERTY_DIR / "paper_discrete.toml"
        subprocess.run([sys.executable, "-m", "aquashield.cli", "verify", str(onnx_path), str(props), "--index",
                        str(index), "--timeout", "10", "--samples", "0"], check=False, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        return onnx_path, index if index.exists() else None, {"algorithm": "reference (hand-written)"}
    onnx_path = Path(cfg.policy)
    if not onnx_path.exists():
        raise DemoError(f"--policy {cfg.policy}: no such file; use {', '.join(policies.NAMES)}, reference or an "
                        "ONNX path")
    index = onnx_path.with_suffix(".shield")
    return onnx_path, index if index.exists() else None, {}


START_CLEARANCE_M = 5.0
"""A random start keeps this far from obstacles (a turning circle), heading for the first target."""
TARGET_CLEARANCE_M = 4.0
"""Random mission targets keep this far from obstacles and walls: a waypoint 2 m from a wall, as the
training scenario allows, cannot be left at speed by a boat that turns on a 5 m circle."""


def mission_points(scenario, seed: int, n: int) -> tuple[tuple[float, float, float], list[tuple[float, float]]]:
    """The start pose (north, east, heading deg) and the mission for ``seed``: the scenario's fixed
    start and targets, or a start drawn ``START_CLEARANCE_M`` clear of obstacles and ``n`` targets
    drawn like the training environment draws them (8-35 m apart, each from the previous one) but
    ``TARGET_CLEARANCE_M`` clear of obstacles."""
    import math

    rng = np.random.default_rng([seed, 7])
    st, t = scenario.start, scenario.targets
    if st.poses:
        n0, e0, h0 = st.poses[0]
    else:
        n0, e0 = scenario.sample_free_point(rng, START_CLEARANCE_M)
        h0 = None
    if t.points:
        pts = [tuple(p) for p in t.points]
    else:
        pts, pos = [], (n0, e0)
        for _ in range(n):
            pos = scenario.sample_free_point(rng, max(t.clearance_m, TARGET_CLEARANCE_M), pos, t.min_distance_m,
                                             t.max_distance_m)
            pts.append(pos)
    if h0 is None:
        h0 = math.degrees(math.atan2(pts[0][1] - e0, pts[0][0] - n0))
    return (n0, e0, h0), pts


class _GroundStation:
    """The demo's GCS: vehicle set-up over MAVLink (never answers the lock-step TIMESYNC)."""

    def __init__(self, port: int):
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                               source_component=190, dialect="ardupilotmega")

    def wait(self, kind: str, timeout: float = 10.0, cond=lambda m: True, resend=None):
        end = time.monotonic() + timeout
        last = 0.0
        while time.monotonic() < end:
            if resend is not None and time.monotonic() - last > 1.0:
                resend()
                last = time.monotonic()
            m = self.conn.recv_match(type=kind, blocking=True, timeout=0.2)
            if m is not None and cond(m):
                return m
        raise DemoError(f"the SITL did not answer with {kind} within {timeout} s")

    def setup(self, targets_latlon: list[tuple[float, float]], home: tuple[float, float]) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        mav = self.conn.mav
        self.wait("TIMESYNC", 60, resend=lambda: mav.heartbeat_send(6, 8, 0, 0, 0))
        self.wait("PARAM_VALUE", cond=lambda m: m.param_id == "MAV_GCS_SYSID" and m.param_value == COMPANION_SYSID,
                  resend=lambda: mav.param_set_send(1, 1, b"MAV_GCS_SYSID", COMPANION_SYSID,
                                                    mavlink.MAV_PARAM_TYPE_INT16))
        items = [home, *targets_latlon]
        mav.mission_count_send(1, 1, len(items), 0)
        sent = set()
        while len(sent) < len(items):
            req = self.wait("MISSION_REQUEST_INT", resend=None)
            lat, lon = items[req.seq]
            mav.mission_item_int_send(1, 1, req.seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                      mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, round(lat * 1e7),
                                      round(lon * 1e7), 0, 0)
            sent.add(req.seq)
        ack = self.wait("MISSION_ACK")
        if ack.type != mavlink.MAV_MISSION_ACCEPTED:
            raise DemoError(f"the SITL refused the mission (MISSION_ACK type {ack.type})")
        self.wait("COMMAND_ACK", cond=lambda m: m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.result == 0,
                  resend=lambda: mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                                       0, 0, 0))
        self.wait("COMMAND_ACK", cond=lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE and m.result == 0,
                  resend=lambda: mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                       mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, 0, 0, 0, 0, 0))

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def close(self) -> None:
        self.conn.close()


def _stop(p: subprocess.Popen | None) -> None:
    if p is None or p.poll() is not None:
        return
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=15)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(timeout=5)


def _plot_and_report(cfg: DemoConfig, out: Path, scenario, rt: dict, status: dict, summary: DemoSummary,
                     provenance: dict, policy_path: Path, index: Path | None) -> None:
    from aquashield.core.geodesy import geodetic_to_ned
    from aquashield.sim_fmu.plot import plot_shielded_path

    rows = [json.loads(x) for x in (out / "runtime" / "decisions.jsonl").read_text().splitlines() if x.strip()]
    o = scenario.sensors
    off = (0.0, 0.0)
    if rt.get("origin"):
        off = geodetic_to_ned(*rt["origin"], o.origin_lat_deg, o.origin_lon_deg)
    pts, states = [], []
    for r in rows:
        if "pos" not in r:
            if pts and r["state"] in ("failsafe", "recovering"):
                pts.append(pts[-1])
                states.append("failsafe")
            continue
        pts.append((r["pos"][0] + off[0], r["pos"][1] + off[1]))
        sh, layer = r.get("shield"), r.get("layer")
        states.append("leg brake" if r["state"] == "brake" else _LAYER_STATES.get(layer) or
                      ("shield in force" if sh and sh["in_force"] else "policy"))
    targets = mission_points(scenario, cfg.seed, cfg.targets)[1]
    reached = [i < summary.targets_reached for i in range(len(targets))]
    plot_shielded_path(out / "trajectory.png", scenario, np.asarray(pts) if pts else np.zeros((0, 2)), states,
                       targets, reached, summary.text().split(":")[0])
    lat = rt.get("latency_ms", {})
    lines = [f"# AquaShield demo: {summary.policy} policy, shield {'on' if summary.shield else 'off'}", "",
             f"Scenario `{summary.scenario}` ({scenario.description}).", "",
             "| | |", "|---|---|",
             f"| targets reached | {summary.targets_reached} / {summary.targets} |",
             f"| collisions | {summary.collisions} |",
             f"| shield interventions | {summary.shield_interventions} |",
             f"| leg brakes (stops before a target more than {LEG_BRAKE.angle_deg:.0f}° off the bow) | "
             f"{summary.leg_brakes} |",
             f"| deadline misses | {summary.deadline_misses} |",
             f"| failsafe cycles | {summary.failsafe_cycles} |"]
    for part in ("total", "filter", "policy", "shield", "io"):
        if part in lat:
            v = lat[part]
            lines.append(f"| cycle latency {part} p50 / p99 / max | {v['p50']:.3f} / {v['p99']:.3f} / "
                         f"{v['max']:.3f} ms |")
    lines += [f"| simulated / wall-clock | {summary.simulated_s:.0f} s / {summary.wall_clock_s:.1f} s |", "",
              "![trajectory](trajectory.png)", "",
              "Path colours: policy's own action, shield in force (a property's precondition holds and its region "
              "is violated or unknown), the shield's properties or its lookahead replaced the command, the "
              "shield's stop, leg brake (both motors astern before a target far off the bow, no policy decision), "
              "failsafe.", "",
              "## Policy", "", f"- file: `{policy_path}`", f"- shield index: `{index}`" if index else "- no index",
              *provenance_markdown(provenance), "",
              "## Files", "",
              "- `sitl.tlog`, `runtime/runtime.tlog`: MAVLink telemetry logs (mavlogdump.py reads them)",
              "- `runtime/decisions.jsonl`: one line per control cycle", "- `runtime/summary.json`, `sitl_status.json`,"
              " `summary.json`: counters"]
    write_atomic(out / "report.md", "\n".join(lines) + "\n")


CODE_KEYS = ("command", "run_by", "selected_by", "how")
"""Provenance values that are commands or calls: set in code spans, so that they read as typed."""


def provenance_markdown(provenance: dict) -> list[str]:
    """A policy's provenance as Markdown lines: scalars and mappings as a nested list, each
    list of records (an ensemble's members, the verification results) as a table of its own
    under the list, so that a report shows what ``<name>.provenance.json`` holds without its
    JSON."""
    items, tables = [], []

    def cell(key: str, value, table: bool = False) -> str:
        text = json.dumps(value) if isinstance(value, (dict, list)) else str(value)
        if table:  # a pipe would end the cell (GitHub's tables take the escape inside code spans too)
            text = text.replace("|", "\\|")
        return f"`{text}`" if key in CODE_KEYS else text

    def bullets(mapping: dict, depth: int) -> None:
        for k, v in mapping.items():
            pad = "  " * depth
            if isinstance(v, dict) and v:
                items.append(f"{pad}- {k}:")
                bullets(v, depth + 1)
            elif isinstance(v, list) and v and all(isinstance(r, dict) for r in v):
                items.append(f"{pad}- {k}: {len(v)}, the table below")
                tables.append((k, v))
            else:
                items.append(f"{pad}- {k}: {cell(k, v)}")

    bullets(provenance, 0)
    for name, rows in tables:
        cols = list(dict.fromkeys(c for r in rows for c in r))
        items += ["", f"### {name}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        items += ["| " + " | ".join(cell(c, r[c], table=True) if c in r else "" for c in cols) + " |"
                  for r in rows]
    return items


def run_demo(cfg: DemoConfig) -> DemoSummary:
    from aquashield.core.geodesy import ned_to_geodetic
    from aquashield.core.mavlink import free_udp_port
    from aquashield.sim_fmu.scenario import load_scenario

    scenario = load_scenario(cfg.scenario)  # a bad scenario or policy is refused before anything is written
    if cfg.policy not in (*policies.NAMES, "reference") and not Path(cfg.policy).exists():
        raise DemoError(f"--policy {cfg.policy}: no such file; use {', '.join(policies.NAMES)}, reference or an "
                        "ONNX path")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    import shutil

    shutil.rmtree(out / "runtime", ignore_errors=True)  # the daemon appends to its logs; a demo starts afresh
    for stale in ("summary.json", "sitl_status.json", "trajectory.png", "report.md"):
        (out / stale).unlink(missing_ok=True)
    policy_path, index, provenance = _resolve_policy(cfg, out)
    if not cfg.shield:
        index = None
    o = scenario.sensors
    start, points = mission_points(scenario, cfg.seed, cfg.targets)
    targets = [ned_to_geodetic(n, e, o.origin_lat_deg, o.origin_lon_deg) for n, e in points]
    home = ned_to_geodetic(start[0], start[1], o.origin_lat_deg, o.origin_lon_deg)
    port = free_udp_port()
    t0 = time.monotonic()
    sitl = daemon = None
    gcs = _GroundStation(port)
    scenario_arg = str(cfg.scenario)
    try:
        sitl = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "sitl", "--scenario", scenario_arg,
                                 "--start", *(str(v) for v in start),
                                 "--mavlink", f"udpin:127.0.0.1:{port}", "--speed", "lockstep", "--seed",
                                 str(cfg.seed), "--tlog", str(out / "sitl.tlog"), "--status-every", "0.2",
                                 "--status-file", str(out / "sitl_status.json"), "--lockstep-timeout", "0",
                                 "--stop-on-collision"],
                                stdout=subprocess.DEVNULL, stderr=open(out / "sitl.err", "w"))  # noqa: SIM115
        gcs.setup(targets, home)
        cmd = [sys.executable, "-m", "aquashield.cli", "run", "--mavlink", f"udpout:127.0.0.1:{port}",
               "--policy", str(policy_path), "--log-dir", str(out / "runtime"), "--lockstep", "--exit-when-done",
               "--max-cycles", str(round(cfg.max_minutes * 600))]
        if index is not None:
            cmd += ["--shield", str(index)]
        if cfg.shield:
            cmd += ["--lookahead"]
        daemon = subprocess.Popen(cmd, stdout=open(out / "runtime.out", "w"),  # noqa: SIM115
                                  stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60 + cfg.max_minutes * 60
        status_path = out / "sitl_status.json"
        while daemon.poll() is None:
            if sitl.poll() is not None:
                status = json.loads(status_path.read_text()) if status_path.exists() else {}
                if status.get("collisions", 0) > 0:
                    break  # the SITL ends the mission at a collision, as it would end on the water
                raise DemoError(f"the SITL stopped (exit {sitl.returncode}); see {out / 'sitl.err'}")
            if time.monotonic() > deadline:
                raise DemoError(f"the mission did not end within {cfg.max_minutes} minutes of wall-clock")
            gcs.drain()
            time.sleep(0.1)
        if daemon.poll() is not None and daemon.returncode not in (0, 1):
            raise DemoError(f"the daemon failed (exit {daemon.returncode}); see {out / 'runtime.out'}")
    finally:
        _stop(daemon)
        _stop(sitl)
        gcs.close()
    wall = time.monotonic() - t0
    rt = json.loads((out / "runtime" / "summary.json").read_text())
    status = json.loads((out / "sitl_status.json").read_text())
    lat = rt.get("latency_ms", {}).get("total")
    summary = DemoSummary(
        policy=cfg.policy if cfg.policy in (*policies.NAMES, "reference") else str(policy_path),
        scenario=scenario.name, shield=cfg.shield, targets=len(targets),
        targets_reached=rt["targets_reached"], collisions=status["collisions"],
        shield_interventions=rt["interventions"], leg_brakes=rt["leg_brakes"], deadline_misses=rt["deadline_misses"],
        failsafe_cycles=rt["failsafe_cycles"], latency_p50_ms=lat["p50"] if lat else None,
        latency_p99_ms=lat["p99"] if lat else None, simulated_s=status["time_s"], wall_clock_s=wall, out=str(out))
    write_atomic(out / "summary.json", json.dumps(asdict(summary), indent=1))
    _plot_and_report(cfg, out, scenario, rt, status, summary, provenance, policy_path, index)
    return summary

"""``aquashield bench runtime``: the daemon's cycle latency and memory against a lock-step SITL.

The SITL and the daemon (``aquashield run --lockstep``) run as their own processes on the
evaluation scenario, with the hand-written reference policy and its shield index (built
with ``aquashield verify`` beforehand); this process arms the vehicle like a ground
station and samples the daemon's resident memory. Each cycle's latency runs from the
arrival of the frame's newest sensor packet to the send of its motor command, split into
filter (prediction, observation), policy (onnxruntime), shield (uncertainty box and index
queries) and I/O (target logic, encoding and sending), as the daemon's summary reports them.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from aquashield.policies.reference import write_reference_policy
from aquashield.runtime.daemon import rss_mb
from aquashield.shield.spec import PROPERTY_DIR


class BenchError(RuntimeError):
    """A part of the benchmark did not start or failed; the message says which."""


PROPERTIES = PROPERTY_DIR / "paper_discrete.toml"


def run_runtime_bench(cycles: int = 10_000, verify_timeout_s: float = 20.0, policy: Path | None = None) -> dict:
    """The daemon against a lock-step SITL; ``policy`` (with its index beside it as ``.shield``)
    instead of the hand-written reference policy, verified here."""
    from pymavlink import mavutil

    from aquashield.core.geodesy import ned_to_geodetic
    from aquashield.core.mavlink import free_udp_port
    from aquashield.sim_fmu.scenario import load_scenario

    sc = load_scenario("evaluation")
    work = Path(tempfile.mkdtemp(prefix="aquashield-bench-runtime-"))
    label = str(policy) if policy is not None else "reference policy"
    if policy is None:
        policy = write_reference_policy(work / "reference.onnx", True, distance_max_m=sc.distance_normaliser_m)
        index = work / "reference.shield"
        subprocess.run([sys.executable, "-m", "aquashield.cli", "verify", str(policy), str(PROPERTIES), "--index",
                        str(index), "--timeout", str(verify_timeout_s), "--samples", "0"], check=False,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if not index.exists():
            raise BenchError(f"verification did not write {index}")
    else:
        index = Path(policy).with_suffix(".shield")
        if not index.is_file():
            raise BenchError(f"{policy} has no shield index beside it ({index}); verify it with `aquashield verify "
                             "... --index` or pass a shipped policy")
    o = sc.sensors
    tour = [list(ned_to_geodetic(n, e, o.origin_lat_deg, o.origin_lon_deg)) for n, e in sc.targets.points]
    (work / "mission.json").write_text(json.dumps({"targets": tour * 50}))
    port = free_udp_port()
    # The SITL listens (udpin) so that both the daemon and this process, the ground station, reach it.
    sitl = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "sitl", "--mavlink", f"udpin:127.0.0.1:{port}",
                             "--speed", "lockstep", "--param", "MAV_GCS_SYSID=245", "--tlog", "",
                             "--status-every", "0", "--lockstep-timeout", "0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, dialect="ardupilotmega")
    daemon = None
    try:
        deadline = time.monotonic() + 60
        while True:  # heartbeats until the SITL, once up, has heard of us (lock-step: it answers with TIMESYNC)
            if time.monotonic() > deadline or sitl.poll() is not None:
                why = sitl.stderr.read().decode()[-2000:] if sitl.poll() is not None else "no answer in 60 s"
                raise BenchError(f"the SITL did not start: {why}")
            gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
            if gcs.recv_match(type="TIMESYNC", blocking=True, timeout=0.5) is not None:
                break
        gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm, as a ground station would
        daemon = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "run", "--mavlink",
                                   f"udpout:127.0.0.1:{port}", "--policy", str(policy), "--shield", str(index),
                                   "--mission", str(work / "mission.json"), "--log-dir", str(work / "logs"),
                                   "--lockstep", "--max-cycles", str(cycles + 10)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        wall0 = time.perf_counter()
        peak = 0.0
        while daemon.poll() is None:
            gcs.recv_match(blocking=False)  # keep the socket drained
            rss = rss_mb(daemon.pid)
            if rss == rss:  # not NaN: the process is still there
                peak = max(peak, rss)
            time.sleep(0.2)
        wall = time.perf_counter() - wall0
        if daemon.returncode != 0:
            raise BenchError(f"the daemon failed: {daemon.stderr.read().decode()[-2000:]}")
    finally:
        for p in (daemon, sitl):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
        gcs.close()
    s = json.loads((work / "logs" / "summary.json").read_text())
    return {"policy": label, "cycles": s["control_cycles"], "wall_s": wall, "latency_ms": s["latency_ms"],
            "rss_mb": s["rss_mb"], "peak_rss_mb": peak, "torch_imported": s["torch_imported"],
            "deadline_misses": s["deadline_misses"],
            "interventions": s["interventions"], "targets_reached": s["targets_reached"],
            "failsafe_cycles": s["failsafe_cycles"], "import_mb": import_costs()}


_IMPORT_STEPS = (
    ("the Python interpreter", ""),
    ("numpy", "import numpy"),
    ("onnxruntime", "import onnxruntime"),
    ("pymavlink (ardupilotmega dialect, mavutil)",
     "import os; os.environ.setdefault('MAVLINK20', '1'); "
     "from pymavlink.dialects.v20 import ardupilotmega; from pymavlink import mavutil"),
    ("the daemon's own modules (aquashield.core, aquashield.runtime)", "import aquashield.runtime.daemon"),
)
_FILTERPY = "import filterpy.kalman"


def import_costs() -> dict[str, float]:
    """Resident memory (MB) each of the daemon's imports adds, in the order the daemon takes them,
    measured in a fresh interpreter; and what ``filterpy.kalman`` would add on top (None where
    filterpy is not installed)."""
    code = "\n".join([
        "import json, sys",
        "def rss():",
        "    for line in open('/proc/self/status'):",
        "        if line.startswith('VmRSS:'):",
        "            return int(line.split()[1]) / 1024",
        "out = []",
        *[f"{stmt}\nout.append(rss())" if stmt else "out.append(rss())" for _, stmt in _IMPORT_STEPS],
        "try:",
        f"    {_FILTERPY}",
        "    out.append(rss())",
        "except ImportError:",
        "    out.append(None)",
        "print(json.dumps(out))",
    ])
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    if r.returncode != 0:
        raise BenchError(f"the import measurement failed: {r.stderr[-2000:]}")
    values = json.loads(r.stdout)
    costs, prev = {}, 0.0
    for (name, _), v in zip(_IMPORT_STEPS, values, strict=False):
        costs[name] = v - prev
        prev = v
    costs["total after imports"] = prev
    costs["filterpy.kalman, not imported (for comparison)"] = None if values[-1] is None else values[-1] - prev
    return costs


def table(r: dict) -> str:
    lines = [f"runtime daemon (its own process), {r['cycles']} lock-step control cycles in {r['wall_s']:.1f} s "
             f"({r['policy']} + shield index, evaluation scenario)",
             "  latency (ms, sensor packet arrival -> motor command sent):",
             "    part      p50      p99      max"]
    for name, v in r["latency_ms"].items():
        lines.append(f"    {name:<7} {v['p50']:7.3f}  {v['p99']:7.3f}  {v['max']:7.3f}")
    lines.append(f"  resident memory {r['rss_mb']:.0f} MB at the end (peak sampled {r['peak_rss_mb']:.0f} MB); "
                 f"torch imported: {r['torch_imported']}")
    lines.append(f"  deadline misses {r['deadline_misses']}; shield interventions {r['interventions']}; "
                 f"targets reached {r['targets_reached']}; failsafe cycles {r['failsafe_cycles']}")
    if r.get("import_mb"):
        lines.append("  resident memory each import adds (MB, a fresh interpreter):")
        for name, mb in r["import_mb"].items():
            lines.append(f"    {name:<62} {'-' if mb is None else f'{mb:6.1f}'}")
    return "\n".join(lines)

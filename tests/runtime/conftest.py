"""The daemon and a lock-step SITL, each in its own thread, over loopback UDP."""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from aquashield.core.geodesy import ned_to_geodetic
from aquashield.core.mavlink import free_udp_port
from aquashield.policies.reference import write_reference_policy
from aquashield.runtime.daemon import Daemon, RuntimeConfig
from aquashield.sim_fmu.scenario import Scenario, load_scenario
from aquashield.sim_fmu.sitl.server import Sitl, SitlConfig

HARBOUR = Path(__file__).with_name("harbour.toml")
COMPANION = 245


def mission_file(path: Path, scenario: Scenario, points=None) -> Path:
    o = scenario.sensors
    pts = points if points is not None else scenario.targets.points
    path.write_text(json.dumps({"targets": [list(ned_to_geodetic(n, e, o.origin_lat_deg, o.origin_lon_deg))
                                            for n, e in pts]}))
    return path


@dataclass
class Pair:
    sitl: Sitl
    daemon: Daemon
    threads: list = field(default_factory=list)
    result: dict = field(default_factory=dict)

    def run(self, timeout: float = 120.0, **run_kw) -> dict:
        t = threading.Thread(target=lambda: self.result.update(self.daemon.run(**run_kw)), daemon=True)
        t.start()
        t.join(timeout)
        assert not t.is_alive(), f"the daemon did not finish in {timeout} s"
        return self.result


@pytest.fixture
def pair(tmp_path):
    made: list[Pair] = []

    def make(discrete: bool = True, scenario: str | Path = HARBOUR, sitl_kw: dict | None = None,
             cfg_kw: dict | None = None, daemon_kw: dict | None = None, policy: Path | None = None,
             arm: bool = True) -> Pair:
        sc = load_scenario(scenario)
        port = free_udp_port()
        if policy is None:
            policy = write_reference_policy(tmp_path / ("ref_d.onnx" if discrete else "ref_c.onnx"), discrete,
                                            distance_max_m=sc.distance_normaliser_m)
        skw = {"params": {"MAV_GCS_SYSID": COMPANION}, "tlog": None, "status_every_s": 0.0, **(sitl_kw or {})}
        sitl = Sitl(SitlConfig(scenario=sc, mavlink=f"udpout:127.0.0.1:{port}", speed="lockstep", **skw))
        dkw = {"mission": mission_file(tmp_path / "mission.json", sc), "log_dir": tmp_path / "logs",
               "lockstep": True, **(daemon_kw or {})}
        daemon = Daemon(f"udpin:127.0.0.1:{port}", policy, dkw.pop("shield", None), RuntimeConfig(**(cfg_kw or {})),
                        **dkw)
        if arm:
            sitl.vehicle.arm(True)
        t = threading.Thread(target=sitl.run, daemon=True)
        t.start()
        p = Pair(sitl, daemon, [t])
        made.append(p)
        return p

    yield make
    for p in made:
        p.sitl.stop()
        p.daemon.stop()
        for t in p.threads:
            t.join(timeout=10)
        p.sitl.close()
        p.daemon.close()

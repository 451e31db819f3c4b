"""The daemon drives the SITL boat over loopback UDP: targets, shield, failsafes, pairing, signing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aquashield.sim_fmu.scenario import Faults


def _decisions(pair) -> list[dict]:
    return [json.loads(line) for line in (pair.daemon.log_dir / "decisions.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("discrete", [True, False], ids=["discrete", "continuous"])
def test_daemon_sails_the_mission_among_obstacles_and_waves(pair, discrete):
    p = pair(discrete=discrete)
    s = p.run(duration_s=90, exit_when_done=True)
    assert s["targets_reached"] == 5, s
    assert p.sitl.vehicle.collisions == 0
    assert s["failsafe_cycles"] == 0 and s["deadline_misses"] == 0
    assert p.sitl.scenario.sea.hs_m > 0
    rc = [r for r in _decisions(p) if r["state"] == "control"]
    assert len(rc) > 300 and all(len(r["obs"]) == 17 for r in rc)
    # The observation the daemon built agrees with the truth of the FMU at the end.
    v = p.sitl.vehicle
    home = p.daemon.origin
    n_true, e_true = v.local(*v.geodetic(*v.position))
    est = p.daemon.est.x
    from aquashield.core.geodesy import geodetic_to_ned

    hn, he = geodetic_to_ned(*home, *v.origin)
    assert np.hypot(est[0] + hn - n_true, est[1] + he - e_true) < 1.5


@pytest.mark.parametrize("angle", [60.0, 180.0], ids=["brake", "no-brake"])
def test_leg_brake_stops_the_boat_before_a_target_behind_it(pair, tmp_path, angle):
    from dataclasses import replace

    from aquashield.runtime.daemon import RuntimeConfig
    from aquashield.sim_fmu.scenario import load_scenario

    from .conftest import HARBOUR, mission_file

    # The harbour without its obstacles; from the start pose (-22, -22) facing North-East a
    # target 17 m ahead, then one behind.
    basin = replace(load_scenario(HARBOUR), circles=(), boxes=())
    mission = mission_file(tmp_path / "out_and_back.json", basin, [(-10.0, -10.0), (-22.0, -22.0)])
    p = pair(scenario=basin, daemon_kw={"mission": mission}, cfg_kw={"leg_brake_angle_deg": angle})
    s = p.run(duration_s=60, exit_when_done=True)
    assert s["targets_reached"] == 2 and p.sitl.vehicle.collisions == 0, s
    rows = _decisions(p)
    brake = [i for i, r in enumerate(rows) if r["state"] == "brake"]
    if angle == 180.0:
        assert not brake and s["leg_brakes"] == 0
        return
    assert s["leg_brakes"] == 1 and s["brake_cycles"] == len(brake)
    assert brake == list(range(brake[0], brake[-1] + 1))  # one stretch, right after the first target
    assert rows[brake[0]]["target"] == 1 and rows[brake[0] - 1].get("reached", rows[brake[0] - 1].get("target")) == 0
    assert 3 <= len(brake) <= RuntimeConfig().leg_brake_max_s / 0.1
    assert all(rows[i]["motors"] == [-1.0, -1.0] for i in brake)
    first, last = rows[brake[0]]["speed"], rows[brake[-1]]["speed"]
    assert first > 1.5 and last < first - 1.0  # it was under way, and slowed
    assert rows[brake[-1] + 1]["state"] == "control"


def test_refuses_to_drive_when_mav_gcs_sysid_names_another_system(pair):
    p = pair(sitl_kw={"params": {"MAV_GCS_SYSID": 255}})
    s = p.run(duration_s=6)
    assert s["control_cycles"] == 0
    assert any("not paired" in e["reason"] for e in s["failsafe_events"])
    assert p.sitl.link.stats.unauthorised > 0  # its (zero) overrides were not acted on either


def _crafted_index(tmp_path, policy, forbidden: list[int]):
    """An index whose one property covers the whole observation space and forbids ``forbidden``;
    a depth-0 verification leaves the root violated or unknown, so it is in force everywhere."""
    from pathlib import Path

    from aquashield.shield.verify import VerifyConfig, run_verify

    spec = tmp_path / "crafted.toml"
    spec.write_text("outputs = 7\n\n[[property]]\nname = \"no_right\"\n"
                    "description = \"crafted: never turn right\"\n"
                    f"lower = {[0.0] * 16 + [-1.0]}\nupper = {[1.0] * 17}\nforbidden_actions = {forbidden}\n")
    index = tmp_path / "crafted.shield"
    run_verify(VerifyConfig(Path(policy), spec, timeout_s=5, workers=1, max_depth=0, index=index, samples=0))
    return index


def test_shield_replaces_actions_the_index_forbids(pair, tmp_path):
    from aquashield.policies.reference import write_reference_policy

    policy = write_reference_policy(tmp_path / "ref.onnx", True, distance_max_m=84.85)
    index = _crafted_index(tmp_path, policy, [0, 1, 2])
    p = pair(policy=policy, daemon_kw={"shield": index})
    s = p.run(duration_s=20, max_cycles=600)
    rows = [r for r in _decisions(p) if r["state"] == "control"]
    assert rows and all(r["action"] not in (0, 1, 2) for r in rows)
    assert s["interventions"] > 0  # the reference controller turns right on the way to the first target
    assert all(r["shield"]["in_force"] == ["no_right"] for r in rows)


def test_failsafe_on_gps_and_lidar_dropout_then_resumes(pair):
    faults = Faults(gps_dropouts=((8.0, 11.0),), lidar_dropouts=((20.0, 22.0),))
    p = pair(sitl_kw={"faults": faults})
    s = p.run(duration_s=30, max_cycles=300)
    reasons = [e["reason"] for e in s["failsafe_events"]]
    assert "GPS stale or invalid" in reasons and "lidar stale or invalid" in reasons
    rows = _decisions(p)
    gps_fs = [r for r in rows if r.get("reason") == "GPS stale or invalid"]
    assert gps_fs and 8.0 < gps_fs[0]["t"] <= 8.0 + 1.0 + 0.2  # within gps_max_age_s of the dropout
    assert any(r["state"] == "control" and r["t"] > 11.5 for r in rows)  # control resumed after it
    # While in failsafe the motors were zero: the vehicle reported trim PWM.
    assert p.sitl.vehicle.mode.name in ("MANUAL", "HOLD")
    assert s["control_cycles"] > 100


def test_signed_link_works_and_forged_commands_are_rejected(pair, tmp_path):
    import os

    from pymavlink import mavutil

    key = os.urandom(32)
    keyfile = tmp_path / "key.bin"
    keyfile.write_bytes(key)
    p = pair(sitl_kw={"signing_key": key}, daemon_kw={"signing_key": keyfile})
    # A forger without the key sends the daemon a new target (DO_REPOSITION) from the GCS's id.
    forger = mavutil.mavlink_connection(f"udpout:127.0.0.1:{p.daemon.link.conn.port.getsockname()[1]}",
                                        source_system=255, dialect="ardupilotmega")
    for _ in range(5):
        forger.mav.command_int_send(245, 191, 0, 192, 0, 0, -1, 0, 0, 0, 454000000, 106000000, 0)
    s = p.run(duration_s=90, exit_when_done=True)
    forger.close()
    assert s["link"]["bad_signature"] >= 5
    assert s["targets_reached"] == 5  # the forged target never replaced the mission
    assert p.sitl.link.stats.bad_signature == 0


def test_failsafe_when_the_sitl_process_is_killed(tmp_path):
    """Real time: the SITL as its own process, killed mid-mission; the daemon must stop driving."""
    import signal
    import subprocess
    import sys
    import threading
    import time

    from aquashield.core.mavlink import free_udp_port
    from aquashield.policies.reference import write_reference_policy
    from aquashield.runtime.daemon import Daemon, RuntimeConfig
    from aquashield.sim_fmu.scenario import load_scenario
    from tests.processes import wait_until, wait_until_serving
    from tests.runtime.conftest import HARBOUR, mission_file

    sc = load_scenario(HARBOUR)
    port = free_udp_port()
    policy = write_reference_policy(tmp_path / "ref.onnx", True, distance_max_m=sc.distance_normaliser_m)
    daemon = Daemon(f"udpin:127.0.0.1:{port}", policy, None, RuntimeConfig(heartbeat_timeout_s=1.5),
                    mission=mission_file(tmp_path / "m.json", sc), log_dir=tmp_path / "logs")
    sitl = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "sitl", "--scenario", str(HARBOUR),
                             "--mavlink", f"udpout:127.0.0.1:{port}", "--param", "MAV_GCS_SYSID=245",
                             "--tlog", "", "--status-every", "0"], stdout=subprocess.DEVNULL)
    result: dict = {}
    # The daemon flies until the test stops it: no fixed run time to outlast a slow start.
    t = threading.Thread(target=lambda: result.update(daemon.run(duration_s=120)), daemon=True)
    t.start()
    try:
        wait_until_serving(sitl, lambda: daemon.stats.control_cycles >= 20, "20 control cycles")
        sitl.send_signal(signal.SIGKILL)
        sitl.wait(timeout=5)
        wait_until(lambda: any(e["reason"] == "vehicle heartbeat lost" for e in daemon.stats.failsafe_events),
                   "the heartbeat-lost failsafe", timeout_s=10)
        time.sleep(0.5)  # a few failsafe cycles after the event, for the log's tail
        daemon.stop()
        t.join(timeout=20)
        assert not t.is_alive(), "the daemon did not stop on request"
    finally:
        if sitl.poll() is None:
            sitl.kill()
        daemon.close()
    assert any(e["reason"] == "vehicle heartbeat lost" for e in result["failsafe_events"])
    rows = [json.loads(x) for x in (tmp_path / "logs" / "decisions.jsonl").read_text().splitlines()]
    last_control = max(i for i, r in enumerate(rows) if r["state"] == "control")
    after = rows[last_control + 1:]
    assert after and all(r["state"] == "failsafe" for r in after)
    assert after[-1]["reason"] == "vehicle heartbeat lost"
    # The kill is noticed within heartbeat_timeout_s plus a cycle.
    lost = next(r["t"] for r in after if r["reason"] == "vehicle heartbeat lost")
    assert lost - rows[last_control]["t"] <= 1.5 + 0.3


def test_mission_item_reached_is_reported_and_lidar_reaches_the_policy_unfiltered(pair):
    p = pair()
    lidar_checks = []
    daemon = p.daemon
    original = daemon.cycle

    def checked_cycle():
        rec = original()
        if rec.get("state") == "control":
            # The SITL is waiting for this frame's answer: its FMU state is the frame's truth.
            truth = p.sitl.vehicle.lidar_m() / p.sitl.scenario.sensors.lidar_range_m
            lidar_checks.append(float(np.max(np.abs(np.asarray(rec["obs"][:15]) - np.clip(truth, 0, 1)))))
        return rec

    daemon.cycle = checked_cycle
    s = p.run(duration_s=90, exit_when_done=True)
    assert s["targets_reached"] == 5
    assert lidar_checks and max(lidar_checks) < 0.002  # cm rounding and 4-decimal logging only
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(daemon.log_dir / "runtime.tlog"), dialect="ardupilotmega")
    reached = []
    while (m := log.recv_match(type="MISSION_ITEM_REACHED")) is not None:
        reached.append(m.seq)
    assert reached == [0, 1, 2, 3, 4]


def test_decision_log_survives_a_killed_daemon(tmp_path):
    """SIGKILL the daemon process mid-run: the decision log holds the cycles up to about a second before."""
    import signal
    import subprocess
    import sys
    import time

    from aquashield.core.mavlink import free_udp_port
    from aquashield.policies.reference import write_reference_policy
    from aquashield.sim_fmu.scenario import load_scenario
    from tests.processes import wait_until_serving
    from tests.runtime.conftest import HARBOUR, mission_file

    sc = load_scenario(HARBOUR)
    port = free_udp_port()
    policy = write_reference_policy(tmp_path / "ref.onnx", True, distance_max_m=sc.distance_normaliser_m)
    logs = tmp_path / "logs"
    daemon = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "run", "--mavlink", f"udpin:127.0.0.1:{port}",
                               "--policy", str(policy), "--mission", str(mission_file(tmp_path / "m.json", sc)),
                               "--log-dir", str(logs)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sitl = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "sitl", "--scenario", str(HARBOUR),
                             "--mavlink", f"udpout:127.0.0.1:{port}", "--param", "MAV_GCS_SYSID=245",
                             "--tlog", "", "--status-every", "0"], stdout=subprocess.DEVNULL)
    decisions = logs / "decisions.jsonl"

    def flying() -> bool:  # kill mid-mission: once 20 cycles have commanded the motors
        return decisions.exists() and decisions.read_text().count('"motors"') >= 20

    try:
        wait_until_serving(daemon, flying, "20 logged control cycles")
        time.sleep(1.0)
        t_kill = time.monotonic()
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(timeout=5)
    finally:
        for p in (daemon, sitl):
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)
    rows = [json.loads(x) for x in (logs / "decisions.jsonl").read_text().splitlines() if x.endswith("}")]
    assert rows, "nothing reached the decision log"
    # Real-time cycles are stamped with the monotonic clock, the same clock as t_kill.
    assert t_kill - rows[-1]["t"] < 1.5, (t_kill, rows[-1]["t"])


def test_daemon_process_stops_cleanly_on_sigterm(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from aquashield.core.mavlink import free_udp_port
    from aquashield.policies.reference import write_reference_policy
    from tests.processes import wait_until_serving

    policy = write_reference_policy(tmp_path / "ref.onnx")
    logs = tmp_path / "logs"
    p = subprocess.Popen([sys.executable, "-m", "aquashield.cli", "run", "--mavlink",
                          f"udpin:127.0.0.1:{free_udp_port()}", "--policy", str(policy), "--log-dir", str(logs)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    decisions = logs / "decisions.jsonl"
    # the first cycle's line comes from the control loop, which runs after the handlers are installed
    wait_until_serving(p, lambda: decisions.exists() and decisions.read_text().endswith("}\n"), "a control cycle")
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode in (0, 1), err
    s = json.loads((logs / "summary.json").read_text())
    assert s["failsafe_events"][0]["reason"] == "no vehicle heartbeat yet" and s["control_cycles"] == 0
    assert "runtime: summary" in out


def test_a_streak_of_missed_deadlines_triggers_the_failsafe(pair):
    import time

    p = pair()
    slow = {"n": 0}
    decide = p.daemon.policy.decide

    def late(obs):
        slow["n"] += 1
        if 30 <= slow["n"] < 34:  # four cycles in a row over the 0.1 s budget
            time.sleep(0.12)
        return decide(obs)

    p.daemon.policy.decide = late
    s = p.run(duration_s=30, max_cycles=150)
    assert s["deadline_misses"] >= 3
    assert any("missed deadlines in a row" in e["reason"] for e in s["failsafe_events"])
    assert s["control_cycles"] > 60  # and control resumed afterwards

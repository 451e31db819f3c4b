"""The main job end to end: SITL and daemon processes, mission upload, summary, plot, report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aquashield.cli import main

HARBOUR = Path(__file__).resolve().parents[1] / "runtime" / "harbour.toml"


@pytest.mark.slow
def test_short_demo_mission_reaches_every_target_and_writes_its_report(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--policy", "reference", "--scenario", str(HARBOUR), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "5/5 targets reached, 0 collisions" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["targets_reached"] == s["targets"] == 5 and s["collisions"] == 0 and s["shield"] is True
    assert s["deadline_misses"] == 0 and s["latency_p99_ms"] < 100
    png = (out / "trajectory.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 20_000
    report = (out / "report.md").read_text()
    assert "| targets reached | 5 / 5 |" in report and "![trajectory](trajectory.png)" in report
    rows = [json.loads(x) for x in (out / "runtime" / "decisions.jsonl").read_text().splitlines()]
    assert sum(r["state"] == "control" for r in rows) > 300
    control = [r for r in rows if r["state"] == "control"]
    assert {r["layer"] for r in control} <= {"policy", "properties", "lookahead", "stop"}
    assert all(r["shield"]["coverage"] in ("outside", "proven", "open") for r in control)
    assert all(r["lookahead"] is not None for r in control)  # the shield's second layer flew every cycle
    rt = json.loads((out / "runtime" / "summary.json").read_text())
    assert sum(rt["coverage"].values()) == len(control)
    assert sum(rt["layers"].values()) == rt["interventions"] == sum(r["layer"] != "policy" for r in control)
    for tlog in (out / "sitl.tlog", out / "runtime" / "runtime.tlog"):
        assert tlog.stat().st_size > 10_000
    # The mission went through the mission protocol: the vehicle's tlog holds the upload.
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(out / "sitl.tlog"), dialect="ardupilotmega")
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK", "MISSION_REQUEST_LIST", "RC_CHANNELS_OVERRIDE"} <= kinds


def test_demo_refuses_a_missing_policy(tmp_path, capsys):
    assert main(["demo", "--policy", str(tmp_path / "none.onnx"), "--out", str(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.slow
def test_demo_runs_are_reproducible(tmp_path):
    from aquashield.demo import DemoConfig, run_demo

    runs = [run_demo(DemoConfig(policy="reference", scenario=str(HARBOUR), shield=False, out=tmp_path / f"run{i}",
                                seed=3)) for i in range(2)]
    keys = ("targets_reached", "collisions", "shield_interventions", "failsafe_cycles", "simulated_s")
    assert [getattr(runs[0], k) for k in keys] == [getattr(runs[1], k) for k in keys]
    a, b = ([json.loads(x) for x in (tmp_path / f"run{i}" / "runtime" / "decisions.jsonl").read_text().splitlines()]
            for i in range(2))
    strip = [{k: v for k, v in r.items() if k != "latency_ms"} for r in a]
    assert strip == [{k: v for k, v in r.items() if k != "latency_ms"} for r in b]


def _leaves(value):
    if isinstance(value, dict):
        for v in value.values():
            yield from _leaves(v)
    elif isinstance(value, list) and value and all(isinstance(r, dict) for r in value):
        for r in value:
            yield from _leaves(r)
    else:
        yield value


@pytest.mark.parametrize("name", ["discrete", "continuous"])
def test_report_lists_the_shipped_provenance_without_its_json(name):
    from aquashield.demo import provenance_markdown

    prov = json.loads((Path(__file__).resolve().parents[2] / "policies" / f"{name}.provenance.json").read_text())
    lines = provenance_markdown(prov)
    text = "\n".join(lines)
    assert "{'" not in text and '{"' not in text  # no record printed as a Python or JSON literal
    for leaf in _leaves(prov):
        assert str(leaf) in text, leaf
    # a list of records is one table: a header, a rule and one row per record
    head = lines.index("### verification") + 2
    assert lines[head].startswith("| property |") and lines[head + 1].startswith("|---|")
    assert [row.split(" | ")[0] for row in lines[head + 2:head + 2 + len(prov["verification"])]] == [
        f"| {v['property']}" for v in prov["verification"]]


def test_report_table_cells_escape_pipes_and_commands_are_code():
    from aquashield.demo import provenance_markdown

    lines = provenance_markdown({"command": "a | b", "members": [{"model": "m|1", "seed": 0}, {"model": "m2"}]})
    assert lines[0] == "- command: `a | b`"  # a list item keeps its pipes
    assert lines[1] == "- members: 2, the table below"
    assert lines[-3:] == ["|---|---|", "| m\\|1 | 0 |", "| m2 |  |"]


@pytest.mark.slow
def test_over_mavlink_a_weak_policy_collides_unshielded_and_not_behind_the_shield(tmp_path):
    """The shipped Rainbow baseline on the default mission's first four targets, the SITL and the
    daemon as separate processes on loopback UDP: unshielded it closes on the tilted pontoon on
    the way to the fourth target and hits it; behind the shield's lookahead it sails all four."""
    from aquashield.demo import DemoConfig, run_demo

    free = run_demo(DemoConfig(policy="baselines/rainbow", shield=False, targets=4, out=tmp_path / "free"))
    assert free.collisions == 1 and free.targets_reached == 3 and free.shield_interventions == 0
    shielded = run_demo(DemoConfig(policy="baselines/rainbow", shield=True, targets=4, out=tmp_path / "shielded"))
    assert shielded.collisions == 0 and shielded.targets_reached == 4
    rows = [json.loads(x) for x in (tmp_path / "shielded" / "runtime" / "decisions.jsonl").read_text().splitlines()]
    layers = {r.get("layer") for r in rows if r["state"] == "control"}
    assert "lookahead" in layers and shielded.shield_interventions > 0
    summary = json.loads((tmp_path / "shielded" / "runtime" / "summary.json").read_text())
    assert sum(summary["layers"].values()) == summary["interventions"] == shielded.shield_interventions

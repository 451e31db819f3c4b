"""The aquashield command line, run as a real process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from fmpy.validation import validate_fmu

EXE = [sys.executable, "-m", "aquashield.cli"]


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*EXE, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_help_lists_the_subcommands():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("fmu", "bench", "demo", "train", "verify", "sitl", "run"):
        assert cmd in out.stdout


def test_fmu_build_writes_a_valid_fmu(tmp_path):
    out = run("fmu", "build", "--out", str(tmp_path), "--boats", "2")
    assert out.returncode == 0, out.stderr
    fmu = tmp_path / "AquaDrone_2.fmu"
    assert fmu.is_file() and validate_fmu(str(fmu)) == []


def test_fmu_info_prints_parameters_and_boat_variables():
    out = run("fmu", "info")
    assert out.returncode == 0, out.stderr
    assert "lidar.maxRange" in out.stdout and "clearance" in out.stdout and "1 boat(s)" in out.stdout


def test_bad_arguments_get_a_message_not_a_traceback(tmp_path):
    out = run("fmu", "build", "--boats", "0")
    assert out.returncode == 2 and "must be at least 1" in out.stderr
    out = run("demo", "--scenario", "nowhere", "--out", str(tmp_path / "demo"))
    assert out.returncode == 2 and "no scenario named 'nowhere'" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "demo").exists()  # refused before anything is written
    for seeds, message in (("1,x", "'1,x' is not a comma-separated list of seeds"),
                           ("0,0", "'0,0': expected distinct non-negative seeds")):
        out = run("bench", "train", "--seeds", seeds, "--out", str(tmp_path / "bench"))
        assert out.returncode == 2 and f"argument --seeds: {message}" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "bench").exists()
    for margin, message in (("1.5", "M = 1.5 must lie in [0, 1.0) metres"), ("x", "'x' is not a distance in metres")):
        out = run("train", "--algo", "per", "--out", str(tmp_path / "margin"), "--collision-margin", margin)
        assert out.returncode == 2 and f"argument --collision-margin: {message}" in out.stderr
    assert not (tmp_path / "margin").exists()


def test_train_sets_the_population_and_resume_keeps_it(tmp_path):
    out = tmp_path / "run"
    args = ["train", "--algo", "per", "--arch", "mlp", "--episodes", "4", "--num-envs", "2", "--out", str(out),
            "--no-verify", "--population-every", "2", "--workers", "1"]
    cp = run(*args, "--children", "2", "--mut-p", "0.1", "--mut-v", "0.3", "--tau", "1", "--replay-share", "0")
    assert cp.returncode == 0, cp.stderr
    assert json.loads((out / "summary.json").read_text())["population"] == {
        "every": 2, "children": 2, "mut_p": 0.1, "mut_v": 0.3, "blend": "crossover", "tau": 1.0, "replay_share": 0.0}
    with open(out / "population.csv") as f:
        assert all(len(row.split(",")[2].split()) == 2 for row in list(f)[1:])  # two children a phase
    clash = run(*args, "--resume", "--tau", "0.6")
    assert clash.returncode == 2 and f"--tau 0.6: the run in {out} started with 1" in clash.stderr
    args[args.index("--episodes") + 1] = "6"
    again = run(*args, "--resume", "--tau", "1")  # the same value, or none, continues
    assert again.returncode == 0, again.stderr
    assert "population.children=2" in again.stderr and json.loads((out / "summary.json").read_text())["episodes"] == 6
    for extra, message in ((["--algo", "ppo", "--tau", "1"], "--tau acts on --algo per/peppo, not ppo"),
                           (["--algo", "gppo", "--replay-share", "0"], "--replay-share acts on --algo grainbow/per"),
                           (["--algo", "per", "--replay-share", "0"], "acts on the feed-forward network"),
                           (["--algo", "per", "--tau", "1.5"], "argument --tau: 1.5 must lie in [0, 1]"),
                           (["--algo", "per", "--mut-v", "-1"], "argument --mut-v: -1.0 must be a finite number"),
                           (["--algo", "per", "--children", "0"], "argument --children: 0 must be at least 1")):
        bad = run("train", "--out", str(tmp_path / "bad"), *extra)
        assert bad.returncode == 2 and message in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
    assert not (tmp_path / "bad").exists()


def test_bench_sim_prints_all_four_figures_and_the_ratio():
    out = run("bench", "sim", "--boats", "8", "--seconds", "0.05", "--rounds", "1")
    assert out.returncode == 0, out.stderr
    for label in ("(a) C harness", "(b) Python fast path, N=1", "(c) Python fast path, N=8", "(d) vector env",
                  "ratio (d)/(a)"):
        assert label in out.stdout


def test_bench_bounds_prints_every_method_beside_the_one_box_sweep():
    out = run("bench", "bounds", "--widths", "0.25", "--batch", "32", "--seconds", "0.05", "--rounds", "1")
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines() if line.strip().startswith("0.25")]
    assert [r[1] for r in rows] == ["interval", "crown-ibp", "crown-ibp,", "crown", "sweep", "sweep,"]
    assert rows[-1][-2] == "1.0x" and all(float(r[-3]) > 0 for r in rows)  # boxes/s, x one box, decided


def test_bench_bracket_builds_a_property_the_verifier_reads_with_seven_free_inputs(tmp_path):
    from aquashield.bench.bracket import FREE, build
    from aquashield.policies import model
    from aquashield.shield.spec import load_vnnlib

    path, share = build(model("baselines/rainbow"), tmp_path / "b.vnnlib")
    spec = load_vnnlib(path, 17, 7)
    lo, hi = spec.boxes[0]
    assert sorted(np.flatnonzero(hi > lo).tolist()) == sorted(FREE)
    assert 0.3 < share < 0.5
    out = run("bench", "bracket", "--timeout", "3", "--workers", "1", "--out", str(tmp_path / "o"))
    assert out.returncode == 0, out.stderr
    assert "7 free inputs" in out.stdout and "inside the bracket" in out.stdout


def test_train_runs_as_a_process_and_refuses_bad_requests(tmp_path):
    out = tmp_path / "run"
    cp = run("train", "--algo", "ppo", "--arch", "mlp", "--episodes", "4", "--num-envs", "2", "--out", str(out),
             "--no-verify", "--collision-margin", "0.25")
    assert cp.returncode == 0, cp.stderr
    assert "ppo (mlp, seed 0): success rate" in cp.stdout and (out / "policy.onnx").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["collision_margin_m"] == 0.25
    again = run("train", "--algo", "ppo", "--arch", "mlp", "--episodes", "4", "--num-envs", "2", "--out", str(out))
    assert again.returncode == 2 and "pass --resume" in again.stderr and "Traceback" not in again.stderr
    missing = run("train", "--algo", "per", "--out", str(tmp_path / "none"), "--resume")
    assert missing.returncode == 2 and "no checkpoint" in missing.stderr
    bad = run("train", "--algo", "per", "--out", str(tmp_path / "x"), "--episodes", "0")
    assert bad.returncode == 2 and "must be at least 1" in bad.stderr


def test_bench_collisions_prints_a_table_and_one_json_object(tmp_path):
    from aquashield.policies.reference import write_reference_policy

    policy = write_reference_policy(tmp_path / "ref.onnx", True)
    out = run("bench", "collisions", str(policy), "--scenarios", "test", "--episodes", "20", "--json")
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)["runs"][0]
    assert r["reached"] + r["collisions"] + r["timeouts"] == 20
    assert sum(r["by_mode"].values()) == r["collisions"] == len(r["collisions_described"])
    out = run("bench", "collisions", str(policy), "--scenarios", "test", "--episodes", "5", cwd=tmp_path)
    assert out.returncode == 0 and "| ref.onnx | test |" in out.stdout  # the policy's path from where it ran
    out = run("bench", "collisions", str(policy), "--shield")
    assert out.returncode == 2 and "has no index beside it" in out.stderr


def test_bench_shield_flies_paired_episodes_and_counts_them_by_layer():
    from aquashield import policies

    policy = str(policies.model("baselines/rainbow"))
    out = run("bench", "shield", policy, "--scenarios", "test,varied", "--episodes", "3", "--test-seeds", "0",
              "--varied-seeds", "100", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert [r["scenario"] for r in result["runs"]] == ["test", "varied"] and result["layers"] == ["properties",
                                                                                                 "lookahead"]
    for r in result["runs"]:
        for side in ("unshielded", "shielded"):
            assert r[side]["reached"] + r[side]["collisions"] + r[side]["timeouts"] == r["episodes"] == 3
            lo, hi = r[side]["success"]["ci95"]
            assert 0.0 <= lo <= r[side]["success"]["rate"] <= hi <= 1.0
        assert not r["index"] and set(r["interventions_by_layer"]) == {"properties", "lookahead", "stop"}
        assert r["interventions_by_layer"]["properties"] == 0  # no index shipped: the lookahead alone
        assert sum(r["prevented_by"].values()) == r["prevented"]
    bad = run("bench", "shield", policy, "--layers", "properties")
    assert bad.returncode == 2 and "has no index beside it" in bad.stderr

"""``aquashield.sim_fmu.evaluate``: the shipped-policy measurement, unshielded and behind the guard."""

from __future__ import annotations

from pathlib import Path

import pytest

from aquashield.cli import main
from aquashield.runtime.guard import ShieldGuard, Verdict
from aquashield.sim_fmu.evaluate import evaluate_policy

POLICIES = Path(__file__).resolve().parents[2] / "policies"


def test_a_shielded_evaluation_flies_the_guard_s_command_and_counts_it(monkeypatch):
    """The guard's replacement is what the boat sails: with a guard that forces Straight on
    every decision, the shielded run is the run of a policy that always goes straight."""
    seen = []

    def straight(self, q, action, trees):
        seen.append(action)
        return 3, Verdict([], replaced=action != 3)

    free = evaluate_policy(POLICIES / "discrete.onnx", "test", 3, 0)
    assert "interventions" not in free
    monkeypatch.setattr(ShieldGuard, "check_discrete", straight)
    forced = evaluate_policy(POLICIES / "discrete.onnx", "test", 3, 0, shield=POLICIES / "discrete.shield")
    assert forced["decisions"] == len(seen) and forced["interventions"] == sum(a != 3 for a in seen) > 0
    assert forced["reached"] + forced["collisions"] + forced["timeouts"] == 3
    # a boat that only goes straight reaches far fewer targets than the policy does
    assert forced["reached"] < free["reached"]


def test_a_guard_that_never_intervenes_changes_nothing(monkeypatch):
    """Each shielded episode is flown from a restored snapshot of its unshielded twin: with a
    guard that passes every action, both runs and the plain evaluation are the same."""
    monkeypatch.setattr(ShieldGuard, "check_discrete",
                        lambda self, q, action, trees: (action, Verdict([])))
    free = evaluate_policy(POLICIES / "discrete.onnx", "test", 6, 0)
    shielded = evaluate_policy(POLICIES / "discrete.onnx", "test", 6, 0, shield=POLICIES / "discrete.shield")
    counts = {k: free[k] for k in ("reached", "collisions", "timeouts")}
    assert {k: shielded[k] for k in counts} == counts == shielded["unshielded_paired"]
    assert shielded["steps"] == free["steps"]  # the same trajectories, step for step
    assert shielded["brake_steps"] == free["brake_steps"] > 0  # the leg brake stopped the boat, and took no decision
    assert shielded["decisions"] == shielded["steps"] - shielded["brake_steps"]
    assert shielded["interventions"] == shielded["shield_caused_collisions"] == 0
    assert shielded["shield_prevented_collisions"] == 0


UNCERTIFIED = Path(__file__).parent / "data" / "uncertified_student.onnx"
"""The discrete student shipped before certified training: it breaks the properties where a
flight rarely goes (the certified one now shipped never does, so its guard never intervenes)."""


def test_the_real_guard_intervenes_on_the_test_scenario(tmp_path):
    # 2 interventions in 3600 episodes over seeds 0-11, the first in seed 2's 119th episode.
    from aquashield.shield.spec import PROPERTY_DIR
    from aquashield.shield.verify import VerifyConfig, run_verify

    index = tmp_path / "uncertified.shield"
    run_verify(VerifyConfig(UNCERTIFIED, PROPERTY_DIR / "paper_discrete.toml", 2.0, 1, index=index, samples=0))
    r = evaluate_policy(UNCERTIFIED, "test", 119, 2, shield=index)
    assert r["shield_repair"] == "nearest"  # the runtime's default, recorded with the figures
    assert r["interventions"] > 0 and r["decisions"] > r["episodes"]
    assert 0 <= r["collisions_after_intervention"] <= r["collisions"]
    assert sum(r["unshielded_paired"].values()) == r["episodes"]
    assert r["shield_caused_collisions"] <= r["collisions"]
    assert r["shield_prevented_collisions"] <= r["unshielded_paired"]["collisions"]


def test_the_repair_rule_is_chosen_and_recorded():
    r = evaluate_policy(POLICIES / "discrete.onnx", "test", 1, 0, shield=POLICIES / "discrete.shield", repair="best-q")
    assert r["shield_repair"] == "best-q"
    with pytest.raises(ValueError, match="shield repair 'closest' is not one of nearest, best-q"):
        evaluate_policy(POLICIES / "discrete.onnx", "test", 1, 0, shield=POLICIES / "discrete.shield",
                        repair="closest")
    c = {"policy": POLICIES / "continuous.onnx", "scenario": "test", "episodes": 1, "seed": 0,
         "shield": POLICIES / "continuous.shield"}
    assert evaluate_policy(**c)["shield_repair"] == "ahead"  # the runtime's default for continuous policies
    assert evaluate_policy(**c, continuous_repair="nearest")["shield_repair"] == "nearest"
    with pytest.raises(ValueError, match="continuous shield repair 'closest' is not one of ahead, nearest"):
        evaluate_policy(**c, continuous_repair="closest")


def test_the_leg_brake_flies_by_default_and_can_be_left_out(capsys):
    """Seed 0's first six targets: most lie far off the bow of a boat under way, so the
    default evaluation brakes; without the brake the same episodes take no braking step."""
    braked = evaluate_policy(POLICIES / "discrete.onnx", "test", 6, 0)
    plain = evaluate_policy(POLICIES / "discrete.onnx", "test", 6, 0, leg_brake=None)
    assert braked["brake_steps"] > 0 and plain["brake_steps"] == 0
    assert braked["leg_brake"] == {"angle_deg": 60.0, "stop_speed_mps": 0.3, "max_s": 3.0}  # recorded as flown
    assert plain["leg_brake"] is None
    assert main(["evaluate", "--policy", str(POLICIES / "discrete.onnx"), "--episodes", "6", "--no-leg-brake"]) == 0
    assert ", 0 leg-brake steps" in capsys.readouterr().out
    assert main(["evaluate", "--policy", str(POLICIES / "discrete.onnx"), "--episodes", "6"]) == 0
    assert f", {braked['brake_steps']} leg-brake steps" in capsys.readouterr().out


def test_an_index_of_another_model_is_refused():
    with pytest.raises(ValueError, match="built for the model with SHA-256"):
        evaluate_policy(POLICIES / "discrete.onnx", "test", 1, 0, shield=POLICIES / "continuous.shield")


def test_the_cli_prints_both_runs(capsys):
    assert main(["evaluate", "--policy", str(POLICIES / "continuous.onnx"), "--shield",
                 str(POLICIES / "continuous.shield"), "--episodes", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].strip().startswith("unshielded: ") and out[1].strip().startswith("shielded: ")
    assert "interventions in" in out[1]
    assert main(["evaluate", "--policy", str(POLICIES / "missing.onnx")]) == 2
    assert "missing.onnx" in capsys.readouterr().err


def test_the_cli_refuses_a_bad_index_before_it_flies(capsys, tmp_path):
    """The index is read before the unshielded run: nothing is printed but the reason."""
    bad = tmp_path / "bad.shield"
    bad.write_text("not an index")
    for index in (bad, POLICIES / "continuous.shield"):
        assert main(["evaluate", "--policy", str(POLICIES / "discrete.onnx"), "--shield", str(index),
                     "--episodes", "2"]) == 2
        out, err = capsys.readouterr()
        assert out == "" and str(index) in err

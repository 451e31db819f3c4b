"""Bad input gets a clear, typed error that names the value and the fix; nothing crashes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aquashield.sim_fmu.fmu import BatchFmu, FmuError
from aquashield.sim_fmu.scenario import ScenarioError, load_scenario


@pytest.mark.parametrize(("params", "pattern"), [
    ({"lidar.maxRange": -1.0}, r"lidar\.maxRange = -1 is below its minimum; use a value >= 0"),
    ({"lidar.maxRange": 0.0}, r"lidar\.maxRange = 0 must be positive"),
    ({"nCircles": 1, "circle[0].north": 80.0}, r"circle\[0\]\.north = 80 puts its centre outside the arena"),
    ({"nBoxes": 1, "box[0].halfWidth": 0.0}, r"box\[0\]\.halfLength = 0: box half extents must be positive"),
    ({"waves.Hs": 0.9}, r"waves\.Hs = 0\.9 lies outside its drift bounds"),
    ({"arena.northMax": -30.0}, r"arena\.northMax = -30 leaves an arena less than 5 m long"),
    ({"solver.step": math.nan}, r"solver\.step = nan is not a finite number"),
    ({"nCircles": 99}, r"nCircles = 99 is out of range; use a value in \[0, 32\]"),
])
def test_invalid_parameters_fail_initialization_with_the_name(params, pattern):
    with pytest.raises(FmuError, match=pattern) as info:
        BatchFmu.open(1, params)
    assert info.value.function in ("fmi2ExitInitializationMode", "fmi2SetReal")
    assert info.value.messages  # the FMU's own log


def test_unknown_parameter_names_are_refused_before_the_fmu_sees_them():
    with pytest.raises(ValueError, match=r"unknown FMU parameter 'lidar\.range'"):
        BatchFmu.open(1, {"lidar.range": 5.0})


@pytest.mark.parametrize("value", [math.nan, math.inf, 1.5, -2.0])
def test_bad_motor_commands_are_refused_and_change_nothing(open_fmu, value):
    fmu = open_fmu(2, {})
    fmu.inputs[:] = 0.5
    fmu.step()
    before = fmu.outputs.copy()
    fmu.inputs[1, 0] = value
    with pytest.raises(FmuError, match=r"boat\[1\]\.leftPower = .*(not a finite number|outside \[-1, 1\])"):
        fmu.step()
    fmu.inputs[1, 0] = 0.5
    fmu.step()  # the instance is still usable
    assert np.isfinite(fmu.outputs).all() and fmu.outputs.tobytes() != before.tobytes()


def test_a_missing_fmu_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="aquashield fmu build"):
        BatchFmu(tmp_path / "nope.fmu")


def test_a_corrupt_fmu_file_is_refused_with_a_message(tmp_path):
    bad = tmp_path / "broken.fmu"
    bad.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(FmuError, match=r"is not a readable FMU.*aquashield fmu build"):
        BatchFmu(bad)


def test_closed_fmu_cannot_step():
    fmu = BatchFmu.open(1, {})
    fmu.close()
    fmu.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        fmu.step()


def test_negative_reset_seed_is_refused(open_fmu):
    from aquashield.sim_fmu.fmu import ResetRequest

    fmu = open_fmu(1, {})
    with pytest.raises(FmuError, match=r"resetSeed = -4 is negative"):
        fmu.request_resets([ResetRequest(0, 0.0, 0.0, 0.0, -4)])


def write(tmp_path, text: str):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(("text", "pattern"), [
    ("name = 'x'\n[arena]\nnorth_min = 0\n", r"unknown key\(s\) \['north_min'\]"),
    ("[sea]\nhs_m = 'high'\n", r"sea\.hs_m = 'high' must be a finite number"),
    ("[sea]\nhs_m = 2.0\n", r"sea\.hs_m = 2\.0 must lie in \[sea\.hs_min_m, sea\.hs_max_m\]"),
    ("[current]\ndirection_spread_deg = 270.0\n", r"current\.direction_spread_deg = 270\.0 must lie in \[0, 180\]"),
    ("[current]\nspeed_spread_mps = -0.1\n", r"current\.speed_spread_mps = -0\.1 must not be negative"),
    ("[[circle]]\nnorth_m = 0\neast_m = 90\nradius_m = 1\n", r"circles\[0\] centre \(0\.0, 90\.0\) lies outside"),
    ("[targets]\nmode = 'sequence'\n", r"needs targets\.points"),
    ("[targets]\nmode = 'spiral'\n", r"targets\.mode = 'spiral' is not one of 'random', 'sequence'"),
    ("[[circle]]\nnorth_m = 0\neast_m = 0\nradius_m = 2\n[targets]\nmode = 'sequence'\npoints = [[0.5, 0.5]]\n",
     r"targets\.points\[0\] = \(0\.5, 0\.5\) is inside or touching an obstacle"),
    ("this is not toml", r"not valid TOML"),
])
def test_malformed_scenarios_are_reported_with_file_key_and_fix(tmp_path, text, pattern):
    with pytest.raises(ScenarioError, match=pattern) as info:
        load_scenario(write(tmp_path, text))
    assert str(tmp_path) in str(info.value)


def test_unknown_scenario_names_list_the_shipped_ones():
    with pytest.raises(ScenarioError, match=r"shipped scenarios are \['evaluation', 'test', 'training', 'varied'\]"):
        load_scenario("trainig")

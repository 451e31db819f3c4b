"""The FMU as other FMI tools see it: fmpy validate / simulate / compile, fmutool -check."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.validation import validate_fmu

from aquashield.sim_fmu.build import build_fmu

BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def fmu_file(tmp_path_factory) -> Path:
    return build_fmu(tmp_path_factory.mktemp("fmu"), n_boats=3)


def test_fmpy_validate_finds_no_problems(fmu_file):
    assert validate_fmu(str(fmu_file)) == []
    out = subprocess.run([str(BIN / "fmpy"), "validate", str(fmu_file)], capture_output=True, text=True)
    assert out.returncode == 0 and "No problems found" in out.stdout


def test_fmpy_simulate_runs_the_default_experiment(fmu_file):
    res = simulate_fmu(str(fmu_file), output=["boat[0].north", "boat[2].lidar[7]", "boat[1].waveElevation"])
    assert res["time"][-1] == pytest.approx(60.0)
    assert np.isfinite(res["boat[0].north"]).all()
    assert res["boat[1].waveElevation"].std() > 0.0  # the default sea moves
    out = subprocess.run([str(BIN / "fmpy"), "simulate", str(fmu_file), "--stop-time", "5"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_fmutool_check_reports_compliance(fmu_file):
    tool = shutil.which("fmutool", path=str(BIN)) or shutil.which("fmutool")
    if tool is None:
        pytest.fail("fmutool is missing: install the dev extra (fmu-manipulation-toolbox)")
    out = subprocess.run([tool, "-input", str(fmu_file), "-check"], capture_output=True, text=True)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text
    assert "compliant with FMI-2.0" in text and "No semantic error" in text
    assert "ERROR" not in text


def test_fmpy_compile_rebuilds_the_binary_from_its_sources(fmu_file, tmp_path):
    if shutil.which("cmake") is None and not (BIN / "cmake").exists():
        pytest.fail("cmake is needed by `fmpy compile`; install cmake")
    work = tmp_path / "copy.fmu"
    with zipfile.ZipFile(fmu_file) as src, zipfile.ZipFile(work, "w") as dst:
        for item in src.infolist():
            if not item.filename.startswith("binaries/"):
                dst.writestr(item, src.read(item))
    out = subprocess.run([str(BIN / "fmpy"), "compile", str(work)], capture_output=True, text=True,
                         env={**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}"})
    assert out.returncode == 0, out.stdout + out.stderr
    with zipfile.ZipFile(work) as z:
        assert any(n.startswith(f"binaries/{fmpy.platform}/") for n in z.namelist())
    res = simulate_fmu(str(work), stop_time=2.0, output=["boat[0].north"])
    ref = simulate_fmu(str(fmu_file), stop_time=2.0, output=["boat[0].north"])
    assert np.allclose(res["boat[0].north"], ref["boat[0].north"], rtol=0, atol=1e-9)


def test_the_build_is_reproducible(tmp_path):
    a = build_fmu(tmp_path / "a", n_boats=2).read_bytes()
    b = build_fmu(tmp_path / "b", n_boats=2).read_bytes()
    assert a == b


def test_model_description_uses_structured_names_and_declares_batches(fmu_file):
    md = read_model_description(str(fmu_file))
    names = {v.name for v in md.modelVariables}
    assert md.variableNamingConvention == "structured"
    assert {"boat[0].north", "boat[2].lidar[14]", "boat[1].leftPower", "lidar.maxRange"} <= names
    assert md.coSimulation.canGetAndSetFMUstate
    with zipfile.ZipFile(fmu_file) as z:
        listed = set(z.namelist())
    assert {"sources/aq_model.c", "sources/aq_fmi2.c", "sources/aq_layout.h", "modelDescription.xml"} <= listed

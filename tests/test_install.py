"""The built wheel installed into fresh virtual environments, used from an empty folder.

The base install is the onboard runtime alone; ``[sim]`` adds what the demo needs. Both
are installed from the wheel this checkout builds, not from the source tree, so that a
module, a policy file or a property file missing from the package shows here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(cmd: list, cwd: Path, timeout: float, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-w", out, ROOT], out, 600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    (whl,) = out.glob("aquashield-*.whl")
    return whl


def _fresh_venv(path: Path, requirement: str) -> Path:
    venv.create(path, with_pip=True)
    py = path / "bin" / "python"
    r = _run([py, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", requirement], path, 900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return py


def _clean_env(tmp: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["AQUASHIELD_CACHE"] = str(tmp / "cache")  # the FMU is built from the installed package's sources
    return env


def test_the_base_install_is_the_runtime_and_names_the_extra_for_the_rest(wheel, tmp_path):
    py = _fresh_venv(tmp_path / "venv", str(wheel))
    empty = tmp_path / "empty"
    empty.mkdir()
    env = _clean_env(tmp_path)
    top = _run([py, "-c", "import importlib.metadata as m; "
                          "print(m.distribution('aquashield').read_text('top_level.txt'))"], empty, 60, env)
    assert top.stdout.split() == ["aquashield"]  # no generic top-level names in site-packages
    code = ("import sys, aquashield.runtime.daemon; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'fmpy', 'gymnasium', 'matplotlib', 'torch', "
            "'scipy', 'filterpy', 'onnx'}))")
    r = _run([py, "-c", code], empty, 120, env)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stderr
    exe = py.parent / "aquashield"
    assert _run([exe, "run", "--help"], empty, 120, env).returncode == 0
    r = _run([exe, "sitl", "--duration", "1"], empty, 120, env)
    assert r.returncode == 2 and "pip install 'aquashield[sim]'" in r.stderr and "Traceback" not in r.stderr
    assert list(empty.iterdir()) == []


def test_the_demo_runs_from_an_empty_folder_after_pip_install_sim(wheel, tmp_path):
    py = _fresh_venv(tmp_path / "venv", f"aquashield[sim] @ {wheel.as_uri()}")
    empty = tmp_path / "empty"
    empty.mkdir()
    r = _run([py.parent / "aquashield", "demo", "--targets", "3", "--max-minutes", "3"], empty, 600,
             _clean_env(tmp_path))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((empty / "demo_output" / "summary.json").read_text())
    assert summary["policy"] == "discrete" and summary["targets"] == 3 and summary["targets_reached"] >= 1
    assert (empty / "demo_output" / "trajectory.png").read_bytes().startswith(b"\x89PNG")

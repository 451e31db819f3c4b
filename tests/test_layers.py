"""The import layers of pyproject.toml's import-linter contracts, checked on the installed layout.

The source folders (core/, runtime/, ...) install as subpackages of ``aquashield``
(setuptools' package-dir mapping), so the contracts are checked on that layout: the
mapped folders are copied under one ``aquashield`` tree, as a wheel installs them.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"


def installed_layout(dest: Path) -> Path:
    """Copies the package folders to ``dest`` as the wheel lays them out; returns ``dest``."""
    mapping = tomllib.loads(PYPROJECT.read_text())["tool"]["setuptools"]["package-dir"]
    for package, folder in sorted(mapping.items(), key=lambda kv: kv[0].count(".")):
        shutil.copytree(ROOT / folder, dest.joinpath(*package.split(".")), dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__", "*.onnx", "*.shield", "*.png"))
    return dest


def test_import_linter_contracts_are_kept(tmp_path):
    layout = installed_layout(tmp_path / "site")
    lint = Path(sys.executable).with_name("lint-imports")
    r = subprocess.run([str(lint), str(PYPROJECT)], cwd=layout, capture_output=True, text=True, timeout=300,
                       env={"PYTHONPATH": str(layout), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


def test_every_source_module_is_in_an_installed_package():
    """No Python file of a mapped folder is left out of the wheel's package list."""
    cfg = tomllib.loads(PYPROJECT.read_text())["tool"]["setuptools"]
    packages = set(cfg["packages"])
    for package, folder in cfg["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            name = ".".join([package, *rel.parts])
            assert name in packages, f"{init} is a package ({name}) missing from [tool.setuptools] packages"

"""The typed configuration loader, and every config file the command line reads fed wrong values.

The property test walks each configuration's dataclass fields (nested ones too), puts one
value of a wrong type or outside the field's range under one key of an otherwise valid file,
and runs the command that reads that file: it must exit with status 2, name the key, and
print no traceback.
"""

from __future__ import annotations

import dataclasses
import enum
import io
import json
import math
import typing
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aquashield.core.config import ConfigError, bounded, build, convert
from aquashield.demo import DemoConfig
from aquashield.runtime.daemon import Mission, RuntimeConfig
from aquashield.sim_fmu.scenario import Scenario


class Colour(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclasses.dataclass(frozen=True)
class Inner:
    gain: float = bounded(1.0, gt=0.0)


@dataclasses.dataclass(frozen=True)
class Outer:
    count: int = bounded(3, ge=1, le=10)
    name: str = "x"
    flag: bool = False
    colour: Colour = Colour.RED
    limit_m: float | None = None
    ids: tuple[int, ...] = bounded((1,), ge=0)
    pair: tuple[float, float] = (0.0, 1.0)
    where: Path = Path("out")
    inner: Inner = dataclasses.field(default_factory=Inner)


def test_a_table_becomes_the_dataclass_with_its_types():
    cfg = build(Outer, {"count": 4, "name": "y", "flag": True, "colour": "blue", "limit_m": 2, "ids": [3, 4],
                        "pair": [1, 2.5], "where": "a/b", "inner": {"gain": 3}})
    assert cfg == Outer(4, "y", True, Colour.BLUE, 2.0, (3, 4), (1.0, 2.5), Path("a/b"), Inner(3.0))
    assert isinstance(cfg.limit_m, float) and isinstance(cfg.inner.gain, float)
    assert build(Outer, {}) == Outer()


@pytest.mark.parametrize("data, message", [
    ({"count": "3"}, "count = '3' must be an integer"),
    ({"count": 3.0}, "count = 3.0 must be an integer"),
    ({"count": True}, "count = True must be an integer"),
    ({"count": 11}, "count = 11 must be >= 1 and <= 10"),
    ({"name": 5}, "name = 5 must be a string"),
    ({"flag": 1}, "flag = 1 must be true or false"),
    ({"colour": "green"}, "colour = 'green' is not one of 'red', 'blue'"),
    ({"limit_m": "far"}, "limit_m = 'far' must be a finite number"),
    ({"limit_m": math.nan}, "limit_m = nan must be a finite number"),
    ({"ids": [1, -2]}, "ids = (1, -2) must be >= 0"),
    ({"ids": 1}, "ids = 1 must be an array of int"),
    ({"ids": ["a"]}, "ids[0] = 'a' must be an integer"),
    ({"pair": [1]}, r"pair = [1] must be an array of 2 entries (float, float)"),
    ({"where": 3}, "where = 3 must be a path"),
    ({"inner": {"gain": 0}}, "inner.gain = 0.0 must be > 0"),
    ({"inner": 2}, "inner = 2 must be a table of keys"),
    ({"bogus": 1}, "unknown key(s) ['bogus']"),
])
def test_a_bad_value_names_its_key_and_the_fix(data, message):
    with pytest.raises(ConfigError) as info:
        build(Outer, data, "f.toml")
    assert message in str(info.value) and str(info.value).startswith("f.toml")


# ------------------------------------------------------------ the property test
def _fields(cls, prefix: str = ""):
    """(dotted key, type, field) of every leaf field of ``cls`` (nested dataclasses walked)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp, key = hints[f.name], prefix + f.name
        if dataclasses.is_dataclass(tp):
            yield from _fields(tp, key + ".")
        yield key, tp, f


def _is_valid(tp, value) -> bool:
    try:
        convert(tp, value, "k")
    except ConfigError:
        return False
    return True


_ANY = st.one_of(st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
                 st.text(max_size=8), st.lists(st.integers(-5, 5), max_size=3),
                 st.lists(st.text(max_size=3), min_size=1, max_size=2), st.just([[1.0, 2.0], [3.0]]))


@st.composite
def _bad_entry(draw, cls):
    """A key of ``cls`` and a value for it that its type or its range refuses."""
    key, tp, f = draw(st.sampled_from(list(_fields(cls))))
    bounds = f.metadata.get("bounds")
    candidates = [_ANY]
    if bounds is not None:  # numbers of the right type, outside the range
        ge, gt, le, lt = bounds
        low = ge if ge is not None else gt
        high = le if le is not None else lt
        if low is not None:
            candidates.append(st.just(low - 1 if tp in (int, tuple[int, ...]) else low - 0.5))
        if high is not None:
            candidates.append(st.just(high + 1 if tp in (int, tuple[int, ...]) else high * 2 + 1))
    value = draw(st.one_of(*candidates).filter(lambda v: not _is_valid(tp, v) or bounds is not None))
    if bounds is not None and _is_valid(tp, value):
        try:
            build(_leaf_owner(cls, key), {key.rsplit(".", 1)[-1]: value})
        except ConfigError:
            pass
        else:
            value = "not a number"  # a value in range after all: use one of the wrong type
    if tp in (tuple[int, ...],) and isinstance(value, int | float) and not isinstance(value, bool):
        value = [value]
    return key, value


def _leaf_owner(cls, key: str):
    for part in key.split(".")[:-1]:
        cls = typing.get_type_hints(cls)[part]
    return cls


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):  # a TOML basic string: control characters and DEL escaped, the rest as it is
        return '"' + "".join(f"\\u{ord(c):04x}" if ord(c) < 0x20 or ord(c) == 0x7F or c in '"\\' else c
                             for c in v) + '"'
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def _write(path: Path, base: dict, key: str, value) -> Path:
    """TOML of ``base`` (nested tables) with ``key`` (dotted) set to ``value``."""
    data = json.loads(json.dumps(base))
    *tables, leaf = key.split(".")
    node = data
    for t in tables:
        node = node.setdefault(t, {})
    node[leaf] = value
    lines: list[str] = []

    def emit(table: dict, name: str) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if name:
            lines.append(f"[{name}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in table.items():
            if isinstance(v, dict):
                emit(v, f"{name}.{k}" if name else k)

    emit(data, "")
    path.write_text("\n".join(lines) + "\n")
    return path


def _run_cli(argv: list[str]) -> tuple[int, str]:
    from aquashield.cli import main

    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse's usage errors
            rc = e.code
    return rc, err.getvalue()


_SCENARIO_BASE = {"name": "p", "arena": {"north_min_m": 0.0, "north_max_m": 30.0, "east_min_m": 0.0,
                                         "east_max_m": 30.0}}

_RUN = ["--mavlink", "udpin:127.0.0.1:9", "--duration", "1"]  # a file that loaded after all would stop soon

LOADERS = {
    # config class: (the command that reads the file, the file's valid base content)
    "runtime": (RuntimeConfig, lambda f, pol: ["run", "--config", str(f), "--policy", str(pol), *_RUN,
                                               "--log-dir", str(f.parent / "out")], lambda d: {}),
    "mission": (Mission, lambda f, pol: ["run", "--mission", str(f), "--policy", str(pol), *_RUN,
                                         "--log-dir", str(f.parent / "out")], lambda d: {"targets": [[45.4, 10.7]]}),
    "scenario": (Scenario, lambda f, pol: ["sitl", "--scenario", str(f), "--tlog", "", "--duration", "0.5"],
                 lambda d: _SCENARIO_BASE),
    "demo": (DemoConfig, lambda f, pol: ["demo", "--config", str(f)], lambda d: {"out": str(d / "out")}),
}


@pytest.fixture(scope="module")
def reference_policy(tmp_path_factory):
    from aquashield.policies.reference import write_reference_policy

    return write_reference_policy(tmp_path_factory.mktemp("pol") / "ref.onnx", True)


@pytest.mark.parametrize("loader", list(LOADERS))
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.filter_too_much])
@given(data=st.data())
def test_every_config_file_refuses_a_bad_value_with_exit_2_and_its_key(loader, data, tmp_path, reference_policy):
    cls, argv, base = LOADERS[loader]
    key, value = data.draw(_bad_entry(cls))
    f = _write(tmp_path / f"{loader}.toml", base(tmp_path), key, value)
    rc, err = _run_cli(argv(f, reference_policy))
    assert rc == 2, (key, value, err)
    assert "Traceback" not in err
    leaf = key.rsplit(".", 1)[-1]
    assert leaf in err or key in err, (key, value, err)
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_a_valid_demo_config_is_read_and_the_flags_override_it(tmp_path):
    f = tmp_path / "demo.toml"
    f.write_text('policy = "continuous"\nseed = 4\ntargets = 3\nshield = false\n')
    cfg = DemoConfig.load(f, seed=5, out=tmp_path / "o")
    assert (cfg.policy, cfg.seed, cfg.targets, cfg.shield, cfg.out) == ("continuous", 5, 3, False, tmp_path / "o")

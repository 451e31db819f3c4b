"""The Ray backend against the local one: same verification, population and sweep results,
and no finished work lost when a Ray worker is killed mid-job.

The tests start a local Ray instance with 2 CPUs (``ray.init``); they need the optional
extra ``aquashield[distributed]`` (installed by ``make test`` and CI).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from aquashield.core.backend import LOCAL, Backend
from aquashield.core.index import write_index
from aquashield.shield.bab import Method, verify
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import load_spec
from aquashield.shield.verify import extend_with_state_invariant

ROOT = Path(__file__).resolve().parents[2]
POLICY = ROOT / "policies" / "baselines" / "rainbow.onnx"  # not proven at the root: the batches have work
PROPERTIES = ROOT / "shield" / "properties" / "paper_discrete.toml"
RAY = Backend("ray")


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray", reason="the ray backend needs pip install 'aquashield[distributed]'")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=True,
             logging_level="WARNING")
    yield ray
    ray.shutdown()


def _ray_workers(task: str) -> list[int]:
    """PIDs of the Ray worker processes running an ``aquashield:TASK`` task now."""
    title = f"ray::aquashield:{task}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if (entry / "cmdline").read_bytes().split(b"\0")[0] == title:
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


def _kill_one(task: str, until, timeout_s: float = 120.0) -> int:
    """SIGKILLs one worker running ``task`` once ``until()`` holds; returns its PID."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pids = _ray_workers(task) if until() else []
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            return pids[0]
        time.sleep(0.02)
    raise AssertionError(f"no Ray worker ran {task} within {timeout_s} s")


# ------------------------------------------------------------------ the core stays Ray-free
def test_the_core_and_the_runtime_never_import_ray():
    code = ("import sys, aquashield.cli, aquashield.core.backend, aquashield.runtime.daemon, aquashield.shield.verify, "
            "aquashield.shield.bab, aquashield.sim_fmu.env, aquashield.training.train, aquashield.bench.train; "
            "aquashield.cli.build_parser(); "
            "print(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_bad_backend_settings_name_the_fix():
    with pytest.raises(ValueError, match=r"local .* or ray"):
        Backend("dask")
    with pytest.raises(ValueError, match="--backend ray"):
        Backend("local", "auto")
    out = subprocess.run([sys.executable, "-m", "aquashield.cli", "verify", str(POLICY), str(PROPERTIES),
                          "--backend", "spark"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "invalid choice: 'spark'" in out.stderr


# ------------------------------------------------------------------ verification
def _spec(prop: int = 0):
    net = load_onnx(POLICY)
    spec, _ = extend_with_state_invariant(net, load_spec(PROPERTIES, None, net.output_size())[prop], horizon=600)
    return net, spec


def _verify(backend: Backend, depth: int, tmp: Path):
    net, spec = _spec()
    res = verify(net, spec, Method.SYMBOLIC, timeout_s=float("inf"), max_depth=depth, workers=2,
                 stop_at_counterexample=False, backend=backend)
    index = tmp / f"{backend.kind}_{depth}.shield"
    write_index(index, net.sha256, [(spec, res)])
    return (res.outcome, res.violation_lower, res.violation_upper, res.boxes, res.counterexample), index.read_bytes()


def test_verification_on_ray_gives_the_local_result_and_index(ray_cluster, tmp_path):
    local, local_index = _verify(LOCAL, 7, tmp_path)
    on_ray, ray_index = _verify(RAY, 7, tmp_path)
    assert on_ray == local
    assert ray_index == local_index
    assert sum(local[3].values()) == 2 ** 7  # the whole depth-7 tree: every leaf decided or left unknown


def test_verify_cli_on_ray_writes_the_same_index(tmp_path):
    pytest.importorskip("ray", reason="the ray backend needs pip install 'aquashield[distributed]'")
    outs = {}
    for kind in ("local", "ray"):
        index = tmp_path / f"{kind}.shield"
        out = subprocess.run([sys.executable, "-m", "aquashield.cli", "verify", str(POLICY), str(PROPERTIES),
                              "--max-depth", "5", "--timeout", "600", "--samples", "0", "--state-horizon", "600",
                              "--index", str(index), "--json", "--backend", kind],
                             capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert out.returncode in (0, 1, 3), out.stderr
        result = json.loads(out.stdout)
        result.pop("seconds")
        for p in result["properties"]:
            p.pop("seconds")
        outs[kind] = (result, index.read_bytes())
    assert outs["ray"] == outs["local"]


@pytest.mark.slow
def test_a_killed_verification_worker_loses_nothing(ray_cluster, tmp_path):
    local, local_index = _verify(LOCAL, 9, tmp_path)
    got: dict = {}
    job = threading.Thread(target=lambda: got.setdefault("ray", _verify(RAY, 9, tmp_path)))
    job.start()
    killed = _kill_one("_worker_decide", until=lambda: True)
    job.join(timeout=600)
    assert not job.is_alive() and killed
    on_ray, ray_index = got["ray"]
    assert on_ray == local and ray_index == local_index


# ------------------------------------------------------------------ population evaluation
def test_population_evaluation_on_ray_equals_local(ray_cluster):
    import functools

    from aquashield.training.nets import Arch, QNet
    from aquashield.training.population import Evaluator, Individual, PopulationConfig, mutate, policy_params

    torch = pytest.importorskip("torch")
    torch.manual_seed(3)
    factory = functools.partial(QNet, Arch.MLP)
    base = policy_params(factory())
    rng = np.random.default_rng(0)
    inds = [Individual(p) for p in (base, *(mutate(base, 0.2, 0.15, rng) for _ in range(2)))]
    cfg = PopulationConfig(workers=2)
    results = {}
    for backend in (LOCAL, RAY):
        with Evaluator(factory, cfg, backend) as ev:
            results[backend.kind] = ev.evaluate(inds, seed=4, keep_transitions=True)
    for a, b in zip(results["local"], results["ray"], strict=True):
        assert (a.targets_reached, a.collisions, a.steps) == (b.targets_reached, b.collisions, b.steps)
        assert len(a.transitions) == len(b.transitions) == a.steps
        for ta, tb in zip(a.transitions, b.transitions, strict=True):
            assert all(np.array_equal(x, y) for x, y in zip(ta, tb, strict=True))


def _metrics(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return [r[:-1] for r in csv.reader(f)]  # the last column is wall-clock


def test_training_with_population_phases_on_ray_equals_local(ray_cluster, tmp_path):
    from aquashield.training.nets import Arch
    from aquashield.training.population import PopulationConfig
    from aquashield.training.rainbow import RainbowConfig
    from aquashield.training.train import Algo, TrainConfig, train

    base = TrainConfig(Algo.PER, tmp_path / "local", Arch.MLP, seed=2, episodes=24, num_envs=4, checkpoint_every=8,
                       best_k=2, verify=False, progress=False,
                       rainbow=RainbowConfig(buffer=2000, learning_starts=200, batch=32),
                       population=PopulationConfig(every=8, children=3, workers=2))
    train(base)
    train(replace(base, out=tmp_path / "ray", backend=RAY))
    assert _metrics(tmp_path / "ray" / "metrics.csv") == _metrics(tmp_path / "local" / "metrics.csv")
    pop = [_metrics(tmp_path / k / "population.csv") for k in ("local", "ray")]  # all but the seconds
    assert pop[0] == pop[1] and len(pop[0]) == 1 + 3


# ------------------------------------------------------------------ the sweep
def _sweep(out: Path, backend: Backend, algos: tuple[str, ...], episodes: int):
    from aquashield.bench.train import BenchTrainConfig
    from aquashield.training.options import Algo, Arch

    return BenchTrainConfig(out, seeds=(0,), episodes=episodes, algos=tuple(Algo(a) for a in algos), arch=Arch.MLP,
                            jobs=2, verify=False, backend=backend)


def test_a_sweep_on_ray_equals_the_local_sweep(ray_cluster, tmp_path):
    from aquashield.bench.train import run, summarise

    for kind, backend in (("local", LOCAL), ("ray", RAY)):
        run(_sweep(tmp_path / kind, backend, ("rainbow", "ppo"), 20), progress=False)
    for algo in ("rainbow", "ppo"):
        a, b = (_metrics(tmp_path / k / "runs" / f"{algo}_s0" / "metrics.csv") for k in ("local", "ray"))
        assert a == b and len(a) == 1 + 20
    table = summarise(_sweep(tmp_path / "ray", RAY, ("rainbow", "ppo"), 20))
    assert set(table) == {"rainbow", "ppo"} and (tmp_path / "ray" / "curves.png").stat().st_size > 0


@pytest.mark.slow
def test_a_killed_training_worker_resumes_from_its_checkpoint(ray_cluster, tmp_path):
    from aquashield.bench.train import run

    episodes = 260
    run(_sweep(tmp_path / "local", LOCAL, ("ppo",), episodes), progress=False)
    cfg = _sweep(tmp_path / "ray", RAY, ("ppo",), episodes)
    run_dir = tmp_path / "ray" / "runs" / "ppo_s0"
    job = threading.Thread(target=run, args=(cfg,), kwargs={"progress": False})
    job.start()
    _kill_one("train_task", until=lambda: (run_dir / "checkpoint.pt").exists())
    job.join(timeout=600)
    assert not job.is_alive()
    assert (run_dir / "summary.json").exists()
    log = (tmp_path / "ray" / "logs" / "ppo_s0.log").read_text()
    assert _metrics(run_dir / "metrics.csv") == _metrics(tmp_path / "local" / "runs" / "ppo_s0" / "metrics.csv")
    assert len(_metrics(run_dir / "metrics.csv")) == 1 + episodes, log

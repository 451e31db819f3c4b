"""``aquashield bench train``: the paper's comparison of the six algorithms over seeds.

Every (algorithm, seed) pair is one ``aquashield train`` run with the same episode
budget, run as independent processes (``--jobs`` at a time; each run is one torch
thread). Writes into ``--out``:

* ``curves.png``: success rate (share of the last 100 episodes) against episodes, mean
  and standard deviation over seeds, one panel per action space;
* ``table.md`` and ``table.json``: per algorithm the final success rate, episodes to
  95 %, wall-clock to 95 % and the verified violation (upper bound and sampled estimate)
  of the run's shipped policy, each as the interquartile mean over seeds with a 95 %
  percentile-bootstrap confidence interval (Agarwal et al., NeurIPS 2021; with one task
  the stratified bootstrap is the plain bootstrap over seeds). A run that never reaches
  95 % counts as budget + 1 episodes and its full wall-clock (a censored value, marked
  with >=);
* ``runs/ALGO_sSEED/``: each run's folder (metrics, policies, shield index, report).

Runs that already finished (``summary.json`` present) are reused, and interrupted ones
resume from their checkpoints, so the benchmark itself can be stopped and restarted.
With ``--backend ray`` every run is a Ray task; a run whose worker dies is retried by Ray
and resumes from its last checkpoint (``--out`` must then be on storage every node mounts).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aquashield.core.backend import LOCAL, Backend
from aquashield.core.files import atomic_path, write_atomic
from aquashield.training.errors import TrainError
from aquashield.training.options import PAPER_ALGOS, Algo, Arch

ALGOS = tuple(a.value for a in PAPER_ALGOS)
LABELS = {"rainbow": "Rainbow", "grainbow": "GRainbow", "per": "PER", "ppo": "PPO", "gppo": "GPPO", "peppo": "PEPPO"}


@dataclass(frozen=True)
class BenchTrainConfig:
    out: Path
    """Output folder."""
    seeds: tuple[int, ...] = (0, 1, 2)
    episodes: int = 2000
    """Episode budget of every run."""
    algos: tuple[Algo, ...] = PAPER_ALGOS
    arch: Arch = Arch.MLP
    """Network of every run (lstm or mlp)."""
    jobs: int = 2
    """Runs at a time."""
    verify_timeout_s: float = 20.0
    """Verification budget per property of each shipped policy."""
    verify: bool = True
    """Verify each run's shipped policy (the table's violation columns)."""
    backend: Backend = LOCAL
    """local: ``jobs`` training processes on this machine; ray: one Ray task per run (and
    Ray tasks for its population and verifier), scheduled on the cluster's CPUs."""


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (25 % trimmed from each end)."""
    x = np.sort(np.asarray(x, np.float64))
    n = x.size
    k = int(0.25 * n)
    return float(x[k:n - k].mean())


def bootstrap_ci(x: np.ndarray, stat=iqm, reps: int = 2000, confidence: float = 0.95, seed: int = 0
                 ) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over the runs (seeds) in ``x``."""
    x = np.asarray(x, np.float64)
    rng = np.random.default_rng(seed)
    vals = np.array([stat(x[rng.integers(0, x.size, x.size)]) for _ in range(reps)])
    a = (1.0 - confidence) / 2
    return float(np.quantile(vals, a)), float(np.quantile(vals, 1 - a))


def _run_dir(cfg: BenchTrainConfig, algo: Algo, seed: int) -> Path:
    return cfg.out / "runs" / f"{algo.value}_s{seed}"


def train_argv(cfg: BenchTrainConfig, algo: Algo, seed: int) -> list[str]:
    """``aquashield train`` arguments of one run, with ``--resume`` when it has a checkpoint."""
    d = _run_dir(cfg, algo, seed)
    argv = ["train", "--algo", algo.value, "--arch", cfg.arch.value, "--seed", str(seed),
            "--episodes", str(cfg.episodes), "--out", str(d), "--verify-timeout", str(cfg.verify_timeout_s),
            "--workers", "2", *cfg.backend.cli_args()]
    if not cfg.verify:
        argv.append("--no-verify")
    if (d / "checkpoint.pt").exists():
        argv.append("--resume")
    return argv


def _log_path(cfg: BenchTrainConfig, algo: Algo, seed: int) -> Path:
    return cfg.out / "logs" / f"{algo.value}_s{seed}.log"


def run_all(cfg: BenchTrainConfig, progress: bool = True) -> None:
    """Runs every missing (algorithm, seed) pair: ``jobs`` processes at a time, or all as Ray tasks."""
    todo = [(a, s) for s in cfg.seeds for a in cfg.algos if not (_run_dir(cfg, a, s) / "summary.json").exists()]
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="bench train runs", unit="run", disable=not progress)
    (cfg.out / "logs").mkdir(parents=True, exist_ok=True)
    try:
        if cfg.backend.is_ray:
            _run_all_ray(cfg, todo, bar)
        else:
            _run_all_local(cfg, todo, bar)
    finally:
        bar.close()


def _failed(cfg: BenchTrainConfig, algo: Algo, seed: int, why: str) -> TrainError:
    return TrainError(f"run {algo.value} seed {seed} failed ({why}); see {_log_path(cfg, algo, seed)}")


def _run_all_local(cfg: BenchTrainConfig, todo: list[tuple[str, int]], bar) -> None:
    running: list[tuple[str, int, subprocess.Popen, object]] = []
    try:
        while todo or running:
            while todo and len(running) < cfg.jobs:
                a, s = todo.pop(0)
                log = open(_log_path(cfg, a, s), "w")  # noqa: SIM115 - closed when the run ends
                cmd = [sys.executable, "-m", "aquashield.cli", *train_argv(cfg, a, s)]
                running.append((a, s, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                       env=os.environ | {"OMP_NUM_THREADS": "1"}), log))
            time.sleep(1.0)
            for item in list(running):
                a, s, proc, log = item
                if proc.poll() is not None:
                    log.close()
                    running.remove(item)
                    bar.update(1)
                    if proc.returncode != 0:
                        raise _failed(cfg, a, s, f"exit {proc.returncode}")
    finally:
        for _, _, proc, log in running:
            proc.terminate()
            proc.wait()
            log.close()


def train_task(cfg: BenchTrainConfig, algo: str, seed: int) -> str:
    """One run inside a Ray worker: ``aquashield train`` as a child process of the worker, its
    output into the run's log. The child dies with the worker (Linux), and Ray's retry after
    the worker died resumes from the run's last checkpoint."""
    if (_run_dir(cfg, algo, seed) / "summary.json").exists():
        return "done before"
    argv = train_argv(cfg, algo, seed)
    with open(_log_path(cfg, algo, seed), "a") as log:
        rc = subprocess.run([sys.executable, "-m", "aquashield.cli", *argv], stdout=log, stderr=subprocess.STDOUT,
                            preexec_fn=_die_with_parent, check=False).returncode
    if rc != 0:
        raise _failed(cfg, algo, seed, f"exit {rc}")
    return "resumed" if "--resume" in argv else "trained"


def _die_with_parent() -> None:
    """In the child, before it runs: on Linux, SIGKILL when the thread that started it dies
    (``PR_SET_PDEATHSIG``), so that a killed worker leaves no run writing beside its retry."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG


def _run_all_ray(cfg: BenchTrainConfig, todo: list[tuple[str, int]], bar) -> None:
    from concurrent.futures import as_completed

    pool = cfg.backend.executor(max(1, len(todo)))
    try:
        futures = {pool.submit(train_task, cfg, a, s): (a, s) for a, s in todo}
        for f in as_completed(futures):
            f.result()
            bar.update(1)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _curve(run: Path, episodes: int) -> np.ndarray:
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    sr = np.array([float(r["success_rate"]) for r in rows])
    out = np.full(episodes, np.nan)
    out[:min(episodes, sr.size)] = sr[:episodes]
    return out


def summarise(cfg: BenchTrainConfig) -> dict:
    """Reads the finished runs' summaries and metrics; writes curves.png, table.md and
    table.json. An algorithm with fewer finished seeds than asked is summarised over those
    (the table's ``runs`` says how many); one with none is left out."""
    table: dict[str, dict] = {}
    curves: dict[str, np.ndarray] = {}
    for a in cfg.algos:
        runs = [_run_dir(cfg, a, s) for s in cfg.seeds if (_run_dir(cfg, a, s) / "summary.json").exists()]
        if not runs:
            continue
        sums = [json.loads((r / "summary.json").read_text()) for r in runs]
        curves[a.value] = np.stack([_curve(r, cfg.episodes) for r in runs])
        final = np.array([s["final_success_rate"] for s in sums])
        reached = [s["episodes_to_95"] is not None for s in sums]
        ep95 = np.array([s["episodes_to_95"] if s["episodes_to_95"] is not None else cfg.episodes + 1 for s in sums])
        wall95 = np.array([s["wall_to_95_s"] if s["wall_to_95_s"] is not None else s["wall_s"] for s in sums])
        row = {"final_success": final, "episodes_to_95": ep95, "wall_to_95_s": wall95,
               "population_share": np.array([s["population_share"] for s in sums])}
        for k in ("violation_upper", "violation_estimate"):
            vals = []
            for s in sums:
                v = [p[k] for p in s.get("verification", []) if p[k] is not None]
                vals.append(float(np.mean(v)) if v else np.nan)
            row[k] = np.array(vals)
        seeds = [json.loads((r / "summary.json").read_text())["seed"] for r in runs]
        table[a.value] = {"runs": len(runs), "seeds": seeds,
                    "reached_95": int(sum(reached)), "censored_95": not all(reached),
                    **{k: {"iqm": iqm(v), "ci95": bootstrap_ci(v), "values": v.tolist()} for k, v in row.items()
                       if not np.isnan(v).any()}}
    _plot(cfg, curves)
    _write_table(cfg, table)
    return table


def _plot(cfg: BenchTrainConfig, curves: dict[str, np.ndarray]) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = [("value-based (7 actions)", ("rainbow", "grainbow", "per")),
              ("policy-gradient (2 motors)", ("ppo", "gppo", "peppo"))]
    panels = [p for p in panels if any(a in curves for a in p[1])] or panels[:1]  # a family that ran
    fig = Figure(figsize=(5.5 * len(panels), 4.2), dpi=110)
    FigureCanvasAgg(fig)
    for i, (title, names) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        for a in names:
            if a not in curves:
                continue
            c = curves[a]
            x = np.arange(1, c.shape[1] + 1)
            m, s = np.nanmean(c, 0), np.nanstd(c, 0)
            ax.plot(x, 100 * m, label=LABELS[a])
            ax.fill_between(x, 100 * (m - s), 100 * (m + s), alpha=0.2)
        ax.axhline(95, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("episode")
        ax.set_ylabel("success rate, last 100 episodes (%)")
        ax.set_ylim(0, 100)
        n = sorted({c.shape[0] for a, c in curves.items() if a in names})
        seeds = "/".join(map(str, n)) + " seed" + ("s" if n != [1] else "")
        ax.set_title(f"{title}, {cfg.arch.value}, {seeds} (mean and s.d.)", fontsize=9)
        if any(a in curves for a in names):
            ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path = cfg.out / "curves.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _fmt(entry: dict | None, scale: float = 1.0, digits: int = 0, censored: bool = False, unit: str = "") -> str:
    if entry is None:
        return "n/a"
    lo, hi = entry["ci95"]
    mark = ">= " if censored else ""
    return f"{mark}{scale * entry['iqm']:.{digits}f}{unit} [{scale * lo:.{digits}f}, {scale * hi:.{digits}f}]"


def _write_table(cfg: BenchTrainConfig, table: dict) -> None:
    lines = [f"Budget {cfg.episodes} episodes, network {cfg.arch.value}. Interquartile mean over seeds [95 % bootstrap "
             "CI].", "",
             "| algorithm | seeds | final success | episodes to 95 % | wall-clock to 95 % | reached 95 % "
             "| population share | violation (upper bound) | violation (sampled) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for a, t in table.items():
        c = t["censored_95"]
        seeds = ",".join(map(str, t["seeds"]))
        lines.append(f"| {LABELS[a]} | {seeds} | {_fmt(t.get('final_success'), 100, 1, unit=' %')} | "
                     f"{_fmt(t.get('episodes_to_95'), censored=c)} | "
                     f"{_fmt(t.get('wall_to_95_s'), 1 / 60, 1, c, ' min')} "
                     f"| {t['reached_95']}/{t['runs']} | {_fmt(t.get('population_share'), 100, 1, unit=' %')} | "
                     f"{_fmt(t.get('violation_upper'), 100, 1, unit=' %')} | "
                     f"{_fmt(t.get('violation_estimate'), 100, 3, unit=' %')} |")
    text = "\n".join(lines) + "\n"
    for name, data in (("table.md", text), ("table.json", json.dumps(table, indent=2) + "\n")):
        write_atomic(cfg.out / name, data)


def run(cfg: BenchTrainConfig, progress: bool = True, summary_only: bool = False) -> str:
    unknown = sorted(a.value for a in set(cfg.algos) - set(PAPER_ALGOS))
    if unknown:
        raise ValueError(f"algorithms {unknown} are not among the paper's; choose from {', '.join(ALGOS)}")
    if not cfg.seeds:
        raise ValueError("give at least one seed")
    cfg.out.mkdir(parents=True, exist_ok=True)
    if not summary_only:
        run_all(cfg, progress)
    if not summarise(cfg):
        raise ValueError(f"{cfg.out}: no finished runs to summarise")
    return (cfg.out / "table.md").read_text()

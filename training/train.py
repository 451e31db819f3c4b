"""``aquashield train``: one algorithm, one seed, one output folder.

An **epoch is one episode** (the paper's convention): the episode counter advances
whenever any boat of the vector environment ends an episode, and the **success rate**
is the share of the last 100 episodes that reached their target. One seed fixes the
initial weights and the environments' target and sea sequences, so every algorithm run
with that seed starts from the same network and sees the same targets.

The output folder gets:

* ``checkpoint.pt``: agent, optimiser, replay or rollout, simulation state and counters,
  written atomically every ``checkpoint_every`` episodes; ``--resume`` continues exactly;
* ``metrics.csv``: one row per episode; ``population.csv``: one row per population phase;
* ``best/``: the ``best_k`` policies with the highest success rate (the paper's selection),
  ``policy.onnx``: the best of them, ``final.onnx``: the last policy;
* ``policy.shield`` and ``report/``: the shield index and verification report of
  ``policy.onnx`` for the shipped properties (``shield/properties/paper_*.toml``);
* ``summary.json``: final success rate, episodes and wall-clock to 95 %, the population
  phase's share of wall-clock, the population's settings and the verification figures.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import os
import subprocess
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields, replace
from enum import Enum
from pathlib import Path

import numpy as np
import torch

from aquashield.core.backend import LOCAL, Backend
from aquashield.core.contract import LEG_BRAKE, ActionMode
from aquashield.core.files import write_atomic
from aquashield.shield.spec import PROPERTY_DIR
from aquashield.sim_fmu.scenario import Scenario, check_collision_margin, load_scenario, with_collision_margin
from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv
from aquashield.training.distill import Distill, DistillConfig
from aquashield.training.errors import TrainError
from aquashield.training.export import check_export, export_policy, policy_metadata
from aquashield.training.nets import Arch, PolicyNet, QNet
from aquashield.training.options import Algo
from aquashield.training.population import Blend, Evaluator, PopulationConfig, population_phase
from aquashield.training.ppo import PPO, PPOConfig
from aquashield.training.rainbow import Rainbow, RainbowConfig
from aquashield.training.replay import NStep
from aquashield.training.teacher import Teacher

WINDOW = 100
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class TrainConfig:
    algo: Algo
    """Learner and population mode."""
    out: Path
    """Output folder."""
    arch: Arch = Arch.LSTM
    """Policy network: the paper's LSTM or the 2 x 64 feed-forward option."""
    seed: int = 0
    """Fixes the initial weights and every random sequence."""
    episodes: int = 2000
    """Training budget in episodes (epochs)."""
    num_envs: int = 8
    """Boats stepped together in one FMU instance."""
    scenario: str = "training"
    """Training scenario (name or TOML path)."""
    checkpoint_every: int = 100
    """Episodes between checkpoints (and best-k candidates)."""
    best_k: int = 5
    """Policies kept by success rate."""
    verify: bool = True
    """Verify the shipped policy and write the shield index after training."""
    verify_timeout_s: float = 30.0
    """Verification budget per property."""
    workers: int = 2
    """Worker processes for the population's evaluation and the verifier."""
    resume: bool = False
    """Continue from ``out/checkpoint.pt``."""
    progress: bool = True
    """Show a progress bar."""
    backend: Backend = LOCAL
    """Where the population's evaluation and the verifier run (local processes or Ray)."""
    teacher: Path | None = None
    """A discrete policy ONNX whose motor commands a policy-gradient learner is pulled
    towards (kickstarting, :mod:`aquashield.training.teacher`); None: no teacher."""
    rainbow: RainbowConfig = field(default_factory=RainbowConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    population: PopulationConfig = field(default_factory=PopulationConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    collision_margin_m: float | None = None
    """Train with a collision counted once the hull's clearance falls to this many metres,
    on the training scenario and on the population's evaluation tour alike
    (``episode.collision_margin_m``); None: each scenario's own (0 in the shipped ones)."""
    leg_brake: bool = False
    """Fly the training episodes with the vehicle's leg brake (``aquashield.core.contract.LEG_BRAKE``),
    as the daemon flies the policy: a distilled student then visits the states the brake
    leaves the boat in. For ``distill`` only: an RL learner would credit its action with the
    steps in which the brake ignored it."""

    @property
    def discrete(self) -> bool:
        """Whether the run trains a discrete policy (output ``q``, the discrete properties)."""
        return self.algo.value_based or (self.algo is Algo.DISTILL and self.distill.student == "discrete")

    def validate(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes} must be at least 1")
        if self.num_envs < 1:
            raise ValueError(f"num_envs={self.num_envs} must be at least 1")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every={self.checkpoint_every} must be at least 1")
        if self.collision_margin_m is not None:
            check_collision_margin(self.collision_margin_m, "collision_margin_m")
        if self.best_k < 1:
            raise ValueError(f"best_k={self.best_k} must be at least 1")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers} must be at least 1")
        if self.teacher is not None and self.algo.value_based:
            raise ValueError(f"--teacher applies to the policy-gradient learners (ppo, gppo, peppo) and distill, "
                             f"not to {self.algo.value}; drop it or train one of those")
        if self.leg_brake and self.algo is not Algo.DISTILL:
            raise ValueError(f"--leg-brake applies to --algo distill, not {self.algo.value}: in a braking step "
                             "the action is ignored, and an RL learner would credit it with the brake's outcome")
        if self.algo is Algo.DISTILL and self.teacher is None:
            raise ValueError("--algo distill needs --teacher: the discrete policy ONNX to distil "
                             "(policies/teacher/discrete.onnx, or a per run's policy.onnx)")


_HERE = Path(__file__).resolve().parent


def git_commit(where: Path = _HERE) -> str:
    """The commit of the code that trains, with ``-dirty`` when tracked files differ from
    it (the run is then not reproducible from the commit alone); "unknown" outside git."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=where, capture_output=True, text=True, timeout=10)

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return "unknown"
        status = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    dirty = status.returncode != 0 or bool(status.stdout.strip())
    return head.stdout.strip() + ("-dirty" if dirty else "")


def make_agent(cfg: TrainConfig) -> Rainbow | PPO | Distill:
    if cfg.algo.value_based:
        return Rainbow(cfg.arch, cfg.num_envs, cfg.rainbow, cfg.seed)
    teacher = None if cfg.teacher is None else Teacher(cfg.teacher, cfg.ppo.motor_range)
    if cfg.algo is Algo.DISTILL:
        from aquashield.shield.spec import load_decision_properties

        return Distill(cfg.arch, cfg.num_envs, cfg.distill, cfg.seed, teacher, cfg.ppo.motor_range,
                       load_decision_properties(property_file(cfg.discrete)))
    return PPO(cfg.arch, cfg.num_envs, cfg.ppo, cfg.seed, teacher)


METRIC_FIELDS = ("episode", "env", "success", "collision", "return", "length", "success_rate", "epsilon", "steps",
                 "wall_s")


@dataclass
class Progress:
    """The trainer's counters (checkpointed)."""

    episodes: int = 0
    steps: int = 0
    wall_s: float = 0.0
    population_s: float = 0.0
    window: deque = field(default_factory=lambda: deque(maxlen=WINDOW))
    returns: np.ndarray | None = None
    lengths: np.ndarray | None = None
    episode_to_95: int | None = None
    wall_to_95_s: float | None = None
    best: list = field(default_factory=list)
    """(success rate, episode, file name) of the kept policies, best first."""
    next_population: int = 0
    next_checkpoint: int = 0

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.window)) if self.window else 0.0


class Trainer:
    def __init__(self, cfg: TrainConfig):
        cfg.validate()
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.mode = ActionMode.DISCRETE if cfg.discrete else ActionMode.CONTINUOUS
        self.agent = make_agent(cfg)
        self.rng = np.random.default_rng(cfg.seed + 7919)
        self.prog = Progress(next_population=cfg.population.every, next_checkpoint=cfg.checkpoint_every)
        self.commit = git_commit()

    def _scenario(self, spec: str) -> Scenario:
        """The scenario ``spec`` with the run's collision margin, if it sets one."""
        m = self.cfg.collision_margin_m
        return load_scenario(spec) if m is None else with_collision_margin(spec, m)

    # ------------------------------------------------------------- the loop
    def run(self) -> dict:
        cfg, out = self.cfg, self.out
        torch.set_num_threads(1)  # small networks: one thread per process is as fast, and leaves a core free
        ckpt = out / "checkpoint.pt"
        if cfg.resume:
            if not ckpt.exists():
                raise TrainError(f"--resume: no checkpoint at {ckpt}; run without --resume to start")
        elif ckpt.exists():
            raise TrainError(f"{out} already holds a run (checkpoint.pt); pass --resume to continue it or choose "
                             "another --out")
        out.mkdir(parents=True, exist_ok=True)
        (out / "best").mkdir(exist_ok=True)
        env = AquaticNavVectorEnv(cfg.num_envs, self._scenario(cfg.scenario), self.mode,
                                  leg_brake=LEG_BRAKE if cfg.leg_brake else None)
        evaluator = None
        try:
            obs, _ = env.reset(seed=cfg.seed)
            fresh = np.ones(cfg.num_envs, bool)
            ignore = np.zeros(cfg.num_envs, bool)
            self.prog.returns, self.prog.lengths = np.zeros(cfg.num_envs), np.zeros(cfg.num_envs, np.int64)
            if cfg.resume:
                obs, fresh, ignore = self._load(ckpt, env)
            p = self.prog
            self._open_metrics(resume=cfg.resume)
            if cfg.algo.blend is not None:
                tour = replace(cfg.population, scenario=self._scenario(cfg.population.scenario))
                evaluator = Evaluator(self._policy_factory(), tour, cfg.backend)
            bar = self._bar()
            t_last = time.perf_counter()
            while p.episodes < cfg.episodes:
                self.agent.begin_episodes(fresh)
                actions = self.agent.act(obs)
                nobs, rew, term, trunc, info = env.step(actions)
                self.agent.observe(obs, actions, rew, nobs, term, trunc, ignore)
                live = ~ignore
                p.steps += int(live.sum())
                p.returns += np.where(live, rew, 0.0)
                p.lengths += live
                ended = (term | trunc) & live
                now = time.perf_counter()
                p.wall_s += now - t_last
                t_last = now
                for e in np.flatnonzero(ended):
                    self._episode_done(int(e), bool(info["is_success"][e]), bool(info["collision"][e]))
                    if bar is not None:
                        bar.update(1)
                self.agent.end_episodes(int(ended.sum()))
                fresh, ignore, obs = ignore, term | trunc, nobs
                if evaluator is not None and p.episodes >= p.next_population:
                    self._population(evaluator)
                    p.next_population += cfg.population.every
                    t_last = time.perf_counter()
                if p.episodes >= p.next_checkpoint or p.episodes >= cfg.episodes:
                    self._keep_best()
                    self._checkpoint(ckpt, env, obs, fresh, ignore)
                    p.next_checkpoint += cfg.checkpoint_every
                    t_last = time.perf_counter()
                if bar is not None:
                    bar.set_postfix(success=f"{p.success_rate:.0%}", steps_s=f"{p.steps / max(p.wall_s, 1e-9):.0f}",
                                    refresh=False)
            if bar is not None:
                bar.close()
        finally:
            if evaluator is not None:
                evaluator.close()
            env.close()
            self._close_metrics()
        return self._finish()

    def _bar(self):
        if not self.cfg.progress:
            return None
        from tqdm import tqdm

        return tqdm(total=self.cfg.episodes, initial=self.prog.episodes, desc=f"train {self.cfg.algo.value}",
                    unit="ep")

    def _episode_done(self, e: int, success: bool, collision: bool) -> None:
        p = self.prog
        p.episodes += 1
        p.window.append(1.0 if success else 0.0)
        if (p.episode_to_95 is None and len(p.window) == WINDOW and p.success_rate >= 0.95
                and getattr(self.agent, "flies_itself", True)):  # (distill: not while the teacher flies)
            p.episode_to_95, p.wall_to_95_s = p.episodes, p.wall_s
        eps = getattr(self.agent, "epsilon", float("nan"))
        self._metrics.writerow([p.episodes, e, int(success), int(collision), f"{p.returns[e]:.4f}", int(p.lengths[e]),
                                f"{p.success_rate:.4f}", f"{eps:.4f}", p.steps, f"{p.wall_s:.2f}"])
        p.returns[e], p.lengths[e] = 0.0, 0

    # ---------------------------------------------------------- population
    def _policy_factory(self):
        if self.cfg.algo.value_based:
            return functools.partial(QNet, self.cfg.arch)
        return functools.partial(PolicyNet, self.cfg.arch, motor_range=self.cfg.ppo.motor_range)

    def _population(self, evaluator: Evaluator) -> None:
        cfg, p = self.cfg, self.prog
        t0 = time.perf_counter()
        norm = None if cfg.algo.value_based else self.agent.obs_normaliser()
        keep = cfg.algo.replays_evaluation(cfg.arch) and cfg.population.replay_share > 0
        report, results = population_phase(self.agent.policy, evaluator, cfg.population, cfg.algo.blend, self.rng,
                                           cfg.seed + p.episodes, norm, keep_transitions=keep)
        if report.winner is not None:
            self.agent.policy_changed()
        if keep:
            self._replay_evaluation(results)
        dt = time.perf_counter() - t0
        p.population_s += dt
        p.wall_s += dt
        new = not (self.out / "population.csv").exists()
        with open(self.out / "population.csv", "a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(["episode", "agent_fitness", "children_fitness", "winner", "seconds"])
            w.writerow([p.episodes, report.fitness[0], " ".join(map(str, report.fitness[1:])),
                        "" if report.winner is None else report.winner, f"{dt:.2f}"])

    def _replay_evaluation(self, results) -> None:
        """A random share of each individual's evaluation steps, as n-step transitions."""
        c = self.cfg.rainbow
        for r in results:
            ns = NStep(1, c.n_step, c.gamma)
            trans = []
            for o, a, rew, no, te, tr in r.transitions:
                trans += ns.push(0, o, a, rew, no, te, tr)
            keep = self.rng.random(len(trans)) < self.cfg.population.replay_share
            self.agent.add_transitions([t for t, k in zip(trans, keep, strict=True) if k])

    # --------------------------------------------------------- best and export
    def _metadata(self, extra: dict | None = None) -> dict[str, str]:
        sc = load_scenario(self.cfg.scenario)
        scales = {"lidar_range_m": sc.sensors.lidar_range_m, "distance_max_m": sc.distance_normaliser_m}
        teacher = getattr(self.agent, "teacher", None)
        if teacher is not None:
            extra = (extra or {}) | {"teacher": json.dumps(teacher.describe())}
        return policy_metadata(self.agent.policy, self.cfg.algo.value, self.cfg.seed, self.commit, extra, scales)

    def _export(self, path: Path, extra: dict | None = None) -> Path:
        norm = None if self.cfg.algo.value_based else self.agent.obs_normaliser()
        export_policy(self.agent.policy, path, self._metadata(extra), norm)
        check_export(self.agent.policy, path, norm)
        return path

    def _keep_best(self) -> None:
        p, k = self.prog, self.cfg.best_k
        if len(p.window) < min(WINDOW, self.cfg.episodes) or not getattr(self.agent, "flies_itself", True):
            return
        sr = p.success_rate
        if len(p.best) >= k and sr < p.best[-1][0]:
            return
        name = f"ep{p.episodes:06d}_sr{round(100 * sr):03d}.onnx"
        self._export(self.out / "best" / name, {"episode": p.episodes, "success_rate": f"{sr:.4f}"})
        p.best.append((sr, p.episodes, name))
        p.best.sort(key=lambda b: (-b[0], -b[1]))
        for _, _, drop in p.best[k:]:
            (self.out / "best" / drop).unlink(missing_ok=True)
        p.best = p.best[:k]

    # --------------------------------------------------------- checkpoints
    def _checkpoint(self, path: Path, env: AquaticNavVectorEnv, obs, fresh, ignore) -> None:
        self._metrics_file.flush()
        os.fsync(self._metrics_file.fileno())
        state = {"version": CHECKPOINT_VERSION, "config": self._config_json(), "agent": self.agent.state_dict(),
                 "env": env.get_state(), "obs": obs, "fresh": fresh, "ignore": ignore,
                 "rng": self.rng.bit_generator.state,
                 "progress": asdict(self.prog) | {"window": list(self.prog.window)}}
        buf = io.BytesIO()
        torch.save(state, buf)
        write_atomic(path, buf.getvalue())

    def _config_json(self) -> dict:
        d = asdict(self.cfg)
        d = {k: (v.value if isinstance(v, Enum) else str(v) if isinstance(v, Path) else v) for k, v in d.items()}
        for k in ("resume", "progress", "episodes", "out", "backend"):
            d.pop(k)
        if self.cfg.teacher is not None:  # the same file: a resumed run must be pulled towards the same commands
            d["teacher"] = f"{d['teacher']} sha256:{self.agent.teacher.sha256}"
        return d

    def _load(self, path: Path, env: AquaticNavVectorEnv):
        try:
            state = torch.load(path, weights_only=False)
        except Exception as e:  # torch raises many kinds for a damaged file
            raise TrainError(f"{path}: cannot read the checkpoint ({e}); it is damaged - start a new run") from None
        if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
            raise TrainError(f"{path}: not an aquashield checkpoint of version {CHECKPOINT_VERSION}")
        mine, theirs = _as_saved(self._config_json(), state["config"])
        diff = sorted(k for k in mine if mine[k] != theirs.get(k))
        if diff:
            raise TrainError(f"{path} was written with other settings ({', '.join(diff)}): "
                             + "; ".join(f"{k}={theirs.get(k)!r} here {mine[k]!r}" for k in diff))
        self.agent.load_state_dict(state["agent"])
        env.set_state(state["env"])
        self.rng.bit_generator.state = state["rng"]
        pd = dict(state["progress"])
        pd["window"] = deque(pd["window"], maxlen=WINDOW)
        self.prog = Progress(**pd)
        self._truncate_metrics(self.prog.episodes)
        return state["obs"], state["fresh"], state["ignore"]

    # ------------------------------------------------------------- metrics
    def _open_metrics(self, resume: bool) -> None:
        path = self.out / "metrics.csv"
        new = not resume or not path.exists()
        self._metrics_file = open(path, "w" if new else "a", newline="")  # noqa: SIM115 - closed in run()
        self._metrics = csv.writer(self._metrics_file)
        if new:
            self._metrics.writerow(METRIC_FIELDS)

    def _close_metrics(self) -> None:
        f = getattr(self, "_metrics_file", None)
        if f is not None:
            f.close()

    def _truncate_metrics(self, episodes: int) -> None:
        """Drops rows written after the checkpoint (the run repeats those episodes)."""
        for name in ("metrics.csv", "population.csv"):  # both start with the episode number
            path = self.out / name
            if not path.exists():
                continue
            with open(path, newline="") as f:
                rows = list(csv.reader(f))
            kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= episodes]
            text = io.StringIO()
            csv.writer(text).writerows(kept)
            write_atomic(path, text.getvalue().encode())

    # -------------------------------------------------------------- finish
    def _finish(self) -> dict:
        cfg, p, out = self.cfg, self.prog, self.out
        self._export(out / "final.onnx", {"episode": p.episodes, "success_rate": f"{p.success_rate:.4f}"})
        if p.best:
            src = out / "best" / p.best[0][2]
            write_atomic(out / "policy.onnx", src.read_bytes())
        else:
            write_atomic(out / "policy.onnx", (out / "final.onnx").read_bytes())
        summary = {"algo": cfg.algo.value, "arch": cfg.arch.value, "action": self.mode.value, "seed": cfg.seed,
                   "scenario": cfg.scenario, "collision_margin_m": cfg.collision_margin_m,
                   "leg_brake": asdict(LEG_BRAKE) if cfg.leg_brake else None,
                   "episodes": p.episodes,
                   "steps": p.steps, "final_success_rate": p.success_rate, "episodes_to_95": p.episode_to_95,
                   "wall_to_95_s": p.wall_to_95_s, "wall_s": p.wall_s,
                   "population_share": p.population_s / p.wall_s if p.wall_s > 0 else 0.0,
                   "best": [{"success_rate": s, "episode": e, "file": f"best/{n}"} for s, e, n in p.best],
                   "commit": self.commit}
        if cfg.algo.blend is not None:
            pop, blend = cfg.population, cfg.algo.blend
            summary["population"] = {"every": pop.every, "children": pop.children, "mut_p": pop.mut_p,
                                     "mut_v": pop.mut_v, "blend": blend.value,
                                     "tau": pop.tau if blend is Blend.CROSSOVER else None,
                                     "replay_share": pop.replay_share if cfg.algo.replays_evaluation(cfg.arch)
                                     else None}
        teacher = getattr(self.agent, "teacher", None)
        if teacher is not None:
            summary["teacher"] = teacher.describe() | (
                {"dagger_iterations": self.agent.iterations} if cfg.algo is Algo.DISTILL
                else {"weight": cfg.ppo.teacher_weight})
        if cfg.verify:
            summary["verification"] = self._verify(out / "policy.onnx")
        write_atomic(out / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
        return summary

    def _verify(self, model: Path) -> list[dict]:
        return verify_policy(model, self.cfg.discrete, self.cfg.scenario, self.cfg.verify_timeout_s,
                             self.cfg.workers, self.out / "policy.shield", self.out / "report", self.cfg.backend,
                             self.cfg.progress)


def property_file(discrete: bool) -> Path:
    """The shipped properties of a discrete or a continuous policy."""
    return PROPERTY_DIR / ("paper_discrete.toml" if discrete else "paper_continuous.toml")


def verify_policy(model: Path, discrete: bool, scenario: str, timeout_s: float, workers: int, index: Path,
                  report: Path, backend: Backend = LOCAL, progress: bool = False) -> list[dict]:
    """Verifies a trained policy on the shipped properties of its action family (the LSTM
    state bounded over the scenario's episode length) and writes its shield index and
    report; returns one summary row per property."""
    from aquashield.core.contract import CONTROL_PERIOD_S
    from aquashield.shield.verify import VerifyConfig, run_verify

    spec = property_file(discrete)
    horizon = round(load_scenario(scenario).episode.time_limit_s / CONTROL_PERIOD_S)
    vc = VerifyConfig(model, spec, timeout_s, workers, index=index, report=report, state_horizon=horizon,
                      backend=backend)
    results, _, _ = run_verify(vc, progress=progress)
    return [{"property": s.name, "result": r.outcome.name.lower(), "violation_lower": r.violation_lower,
             "violation_upper": r.violation_upper,
             "violation_estimate": None if r.estimate is None else r.estimate.value,
             "method": r.method, "decided_by": r.decided_by,
             "max_depth": max(r.tree.depth),
             "boxes": r.boxes, "seconds": round(r.seconds, 3), "timeout_s": timeout_s} for s, r in results]


def certificate(verification: list[dict]) -> dict:
    """The certificate of a verified policy from its verification rows: the share of each
    property's box proven to hold, how (method, deepest sub-box, sub-boxes, seconds, budget),
    and the least proven share. Rows written before the certificate was recorded lack the
    method and the figures. The proven share is one less the violation's upper bound."""
    props = {v["property"]: {"proven_share": round(1.0 - v["violation_upper"], 6),
                             "result": v["result"], **{k: v[k] for k in ("method", "decided_by", "max_depth", "boxes",
                                                                         "seconds", "timeout_s") if k in v}}
             for v in verification}
    return {"least_proven_share": min((p["proven_share"] for p in props.values()), default=0.0), "properties": props}


FIXED_ON_RESUME = {"rainbow": (), "ppo": (), "distill": (), "population": ("every", "workers")}
"""Settings that a resumed run takes from its checkpoint (the agent's hyperparameters, which
the command line does not set), except the fields named, which the command line does set."""


LEGACY_ON_RESUME = {"distill": {"obey_properties": False, "student": "continuous"}}
"""Settings added since a checkpoint was written, with the value its run had without them."""
LEGACY_TOP_ON_RESUME = {"collision_margin_m": None, "leg_brake": False}
"""The same for the settings outside the groups."""


def _as_saved(mine: dict, theirs: dict) -> tuple[dict, dict]:
    """A run's settings and its checkpoint's, comparable: in each group of settings the
    checkpoint's gets the legacy values of the settings added since it was written, and only
    the settings it then holds are compared (one added since without a legacy value keeps its
    default, which the run had in effect)."""
    mine, theirs = dict(mine), LEGACY_TOP_ON_RESUME | dict(theirs)
    for group, value in theirs.items():
        if isinstance(value, dict) and isinstance(mine.get(group), dict):
            theirs[group] = LEGACY_ON_RESUME.get(group, {}) | value
            mine[group] = {k: v for k, v in mine[group].items() if k in theirs[group]}
    return mine, theirs


def resume_settings(cfg: TrainConfig) -> tuple[TrainConfig, list[str]]:
    """``cfg`` with the learner's and the population's settings of the checkpoint in
    ``cfg.out``, so that ``--resume`` continues a run with the settings it started with
    even where a default has changed since (a new default learning rate, say); also the
    list of the settings taken ("rainbow.lr=0.0005 (default now 0.00025)"). A missing or
    unreadable checkpoint returns ``cfg`` unchanged: :meth:`Trainer.run` says what is wrong
    with it."""
    try:
        theirs = torch.load(cfg.out / "checkpoint.pt", weights_only=False)["config"]
    except Exception:  # the trainer reports the damaged or missing file itself
        return cfg, []
    taken, changes = [], {}
    for group, keep in FIXED_ON_RESUME.items():
        mine, saved = getattr(cfg, group), theirs.get(group)
        if not isinstance(saved, dict):
            continue
        saved = LEGACY_ON_RESUME.get(group, {}) | saved
        known = {f.name for f in fields(mine)}
        update = {k: v for k, v in saved.items() if k in known and k not in keep and getattr(mine, k) != v}
        if update:
            changes[group] = replace(mine, **update)
            taken += [f"{group}.{k}={v!r} (default now {getattr(mine, k)!r})" for k, v in sorted(update.items())]
    return replace(cfg, **changes), taken


def train(cfg: TrainConfig) -> dict:
    return Trainer(cfg).run()

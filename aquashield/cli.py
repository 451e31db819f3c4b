"""``aquashield``: one command line for the toolchain.

``fmu build|info``, ``train``, ``ship``, ``reshield``, ``evaluate``, ``verify``, ``sitl``, ``run``,
``demo`` and ``bench sim|sitl|runtime|verify|index|backends|train``. Each subcommand parses
its arguments into its job's typed configuration, by name; errors in what the user gave
(a bad value, a missing file, a corrupt model) exit with status 2 and a message naming
the value and the fix.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aquashield.training.options import PAPER_ALGOS, SHIPPED_NAMES, Algo, Arch, Candidates, Student


def _cmd_fmu_build(args: argparse.Namespace) -> int:
    from aquashield.sim_fmu.build import build_fmu

    path = build_fmu(Path(args.out), args.boats)
    print(f"wrote {path}")
    return 0


def _cmd_fmu_info(args: argparse.Namespace) -> int:
    from fmpy import read_model_description

    from aquashield.sim_fmu.build import cached_fmu

    path = Path(args.fmu) if args.fmu else cached_fmu(args.boats)
    if not path.is_file():
        print(f"error: {path} does not exist; build it with `aquashield fmu build --out DIR`", file=sys.stderr)
        return 2
    try:
        md = read_model_description(str(path))
    except Exception as e:  # fmpy raises several kinds for unreadable archives
        print(f"error: {path} is not a readable FMU ({e})", file=sys.stderr)
        return 2
    variables = md.modelVariables
    boats = sum(v.name.endswith(".leftPower") for v in variables)
    print(f"{path}\n  FMI {md.fmiVersion} Co-Simulation, model '{md.modelName}', GUID {md.guid}")
    print(f"  {boats} boat(s), {len(variables)} variables; {md.description}")
    print(f"  default experiment: 0 .. {md.defaultExperiment.stopTime} s, step {md.defaultExperiment.stepSize} s")
    print("\n  parameters (global):")
    for v in variables:
        if v.causality == "parameter" and "[" not in v.name:
            unit = f" {v.unit}" if getattr(v, "unit", None) else ""
            print(f"    {v.name:<24} = {v.start}{unit:<6}  {v.description}")
    print("    circle[i].north/east/radius, box[i].north/east/halfLength/halfWidth/angle: obstacles")
    print("\n  per boat k (boat[k].<name>):")
    for v in variables:
        if v.name.startswith("boat[0]."):
            print(f"    {v.causality:<7} {v.name.removeprefix('boat[0].'):<18} {v.description}")
    return 0


def _cmd_bench_sim(args: argparse.Namespace) -> int:
    from aquashield.bench.sim import run_bench

    result = run_bench(args.boats, args.seconds, args.scenario, args.rounds)
    print(result.table())
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from aquashield.shield.bab import Method
    from aquashield.shield.verify import VerifyConfig, main_verify

    cfg = VerifyConfig(model=Path(args.model), spec=Path(args.spec), timeout_s=args.timeout, workers=args.workers,
                       method=Method[args.method.upper()], max_depth=args.max_depth,
                       index=Path(args.index) if args.index else None,
                       report=Path(args.report) if args.report else None, samples=args.samples, metric=args.metric,
                       state_horizon=args.state_horizon, backend=_backend(args))
    if cfg.timeout_s <= 0:
        raise ValueError(f"--timeout {cfg.timeout_s} must be positive (seconds per property)")
    return main_verify(cfg, args.json)


def _distill_config(args: argparse.Namespace, DistillConfig):
    """The distillation settings of ``train``'s options; ``--certified-margin`` is in logits
    for a discrete student, in motor power for a continuous one."""
    student = args.student or "continuous"
    margin = {}
    if args.certified_margin is not None:
        margin = {"certified_margin" if student == "discrete" else "certified_motor_margin": args.certified_margin}
    return DistillConfig(student=student, certified_weight=args.certified_weight or 0.0, **margin)


def _cmd_train(args: argparse.Namespace) -> int:
    from aquashield.training.distill import DistillConfig
    from aquashield.training.nets import Arch
    from aquashield.training.population import PopulationConfig
    from aquashield.training.train import Algo, TrainConfig, resume_settings, train

    for flag in ("certified_weight", "certified_margin"):
        if getattr(args, flag) is not None and args.algo != "distill":
            raise ValueError(f"--{flag.replace('_', '-')} applies to --algo distill, not {args.algo}; drop it")
    if args.student and args.algo != "distill":
        raise ValueError(f"--student applies to --algo distill, not {args.algo}; drop it (a {args.algo} run's "
                         f"action space follows from its algorithm)")
    # distill fits a feed-forward student
    algo, arch = Algo(args.algo), Arch(args.arch or ("mlp" if args.algo == "distill" else "lstm"))
    _check_population_options(args, algo, arch)
    cfg = TrainConfig(algo=algo, out=Path(args.out), arch=arch, seed=args.seed, episodes=args.episodes,
                      num_envs=args.num_envs, scenario=args.scenario, checkpoint_every=args.checkpoint_every,
                      best_k=args.best_k, verify=not args.no_verify, verify_timeout_s=args.verify_timeout,
                      workers=args.workers, resume=args.resume, progress=sys.stderr.isatty() or args.progress,
                      backend=_backend(args),
                      population=PopulationConfig(every=args.population_every, workers=args.workers,
                                                  **{k: getattr(args, k) for k in POPULATION_OPTIONS
                                                     if getattr(args, k) is not None}),
                      teacher=Path(args.teacher) if args.teacher else None,
                      distill=_distill_config(args, DistillConfig),
                      collision_margin_m=args.collision_margin, leg_brake=args.leg_brake)
    if cfg.verify_timeout_s <= 0:
        raise ValueError(f"--verify-timeout {cfg.verify_timeout_s} must be positive (seconds per property)")
    if cfg.resume:
        cfg, taken = resume_settings(cfg)
        for name in POPULATION_OPTIONS:
            mine, theirs = getattr(args, name), getattr(cfg.population, name)
            if mine is not None and mine != theirs:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag} {mine:g}: the run in {cfg.out} started with {theirs:g}, which --resume "
                                 f"keeps; drop {flag} or start a new run in another --out")
        if taken:
            print(f"--resume: the run keeps the settings it started with: {', '.join(taken)}", file=sys.stderr)
    s = train(cfg)
    rate = f"{100 * s['final_success_rate']:.1f} %"
    to95 = (f"{s['episodes_to_95']} episodes, {s['wall_to_95_s']:.0f} s" if s["episodes_to_95"] is not None
            else "not reached")
    print(f"{cfg.algo.value} ({cfg.arch.value}, seed {cfg.seed}): success rate {rate} over the last 100 episodes; "
          f"95 %: {to95}; population phase {100 * s['population_share']:.1f} % of {s['wall_s']:.0f} s")
    for v in s.get("verification", []):
        est = "" if v["violation_estimate"] is None else f", sampled {100 * v['violation_estimate']:.3f} %"
        print(f"  {v['property']}: {v['result']}, violation {100 * v['violation_lower']:.2f} % .. "
              f"{100 * v['violation_upper']:.2f} %{est}")
    print(f"wrote {cfg.out}/policy.onnx" + (f", {cfg.out}/policy.shield" if cfg.verify else ""))
    return 0


POPULATION_OPTIONS = ("children", "mut_p", "mut_v", "tau", "replay_share")
"""The population's settings that ``train`` takes from the command line."""


def _check_population_options(args: argparse.Namespace, algo, arch) -> None:
    """Refuses a population flag that would act on nothing: any of them without a population,
    tau without a crossover (GDRL replaces), the replay share without a replay that takes
    evaluation transitions."""
    from aquashield.training.population import Blend
    from aquashield.training.train import Algo

    acts_on = {"tau": lambda a: a.blend is Blend.CROSSOVER,
               "replay_share": lambda a: a.value_based and a.blend is not None}
    for name in POPULATION_OPTIONS:
        acts = acts_on.get(name, lambda a: a.blend is not None)
        if getattr(args, name) is not None and not acts(algo):
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} acts on --algo {'/'.join(a.value for a in Algo if acts(a))}, not "
                             f"{algo.value}; drop it or pick one of those")
    if args.replay_share is not None and not algo.replays_evaluation(arch):
        raise ValueError(f"--replay-share acts on the feed-forward network (--arch mlp), not {arch.value}: the "
                         f"LSTM's replay takes no evaluation transitions (they lack the recurrent state); drop it "
                         f"or pass --arch mlp")


def _cmd_bench_train(args: argparse.Namespace) -> int:
    from aquashield.bench.train import BenchTrainConfig, run

    cfg = BenchTrainConfig(out=Path(args.out), seeds=args.seeds, episodes=args.episodes, algos=args.algos,
                           arch=Arch(args.arch),
                           jobs=args.jobs, verify_timeout_s=args.verify_timeout, verify=not args.no_verify,
                           backend=_backend(args))
    print(run(cfg, progress=sys.stderr.isatty(), summary_only=args.summary_only))
    print(f"curves: {cfg.out / 'curves.png'}; table: {cfg.out / 'table.md'}")
    return 0


def _cmd_ship(args: argparse.Namespace) -> int:
    from aquashield.training.ship import ShipConfig, ship

    cfg = ShipConfig(runs=[Path(r) for r in args.runs], name=args.name, dest=Path(args.dest),
                     eval_episodes=args.eval_episodes, test_episodes=args.test_episodes, seed=args.seed,
                     run_by=args.run_by, candidates=args.candidates, verify_timeout_s=args.verify_timeout,
                     workers=args.workers, min_certified=args.min_certified, allow_uncertified=args.allow_uncertified)
    prov = ship(cfg)
    t, s = prov["test_scenario_targets_unshielded_env"], prov["test_scenario_targets_shielded_env"]
    print(f"shipped {prov['model']} ({prov['algorithm']} seed {prov['seed']}) as {cfg.dest / cfg.name}.onnx: "
          f"{t['reached']}/{t['episodes']} test-scenario targets unshielded ({t['collisions']} collisions, "
          f"{t['timeouts']} time-outs), {s['reached']} shielded ({s['collisions']} collisions, "
          f"{s['interventions']} interventions; collisions it caused {s['shield_caused_collisions']}, prevented "
          f"{s['shield_prevented_collisions']}); least proven share of a property box "
          f"{100 * prov['certificate']['least_proven_share']:.2f} %")
    return 0


def _cmd_reshield(args: argparse.Namespace) -> int:
    from aquashield.training.ship import ReshieldConfig, reshield

    cfg = ReshieldConfig(name=args.name, why=args.why, dest=Path(args.dest), test_episodes=args.test_episodes,
                         seed=args.seed, verify_timeout_s=args.verify_timeout, workers=args.workers,
                         scenario=args.scenario)
    prov = reshield(cfg)
    s = prov["test_scenario_targets_shielded_env"]
    print(f"{cfg.dest / cfg.name}.shield rebuilt for {prov['reshielded']['properties']}: "
          f"{s['reached']}/{s['episodes']} test-scenario targets shielded ({s['collisions']} collisions, "
          f"{s['interventions']} interventions; collisions it caused {s['shield_caused_collisions']}, prevented "
          f"{s['shield_prevented_collisions']})")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from aquashield.core.contract import LEG_BRAKE
    from aquashield.runtime.lookahead import LookaheadConfig
    from aquashield.sim_fmu.evaluate import evaluate_policy

    if args.shield:  # a wrong or damaged index is refused before the unshielded run, not after it
        from aquashield.core.index import load_index
        from aquashield.runtime.policy import Policy

        load_index(args.shield, Policy(args.policy).sha256)
    lookahead = None if args.no_lookahead else LookaheadConfig()
    shielding = bool(args.shield) or args.lookahead
    runs = [("unshielded", False)] + ([("shielded", True)] if shielding else [])
    for label, shielded in runs:
        r = evaluate_policy(args.policy, args.scenario, args.episodes, args.seed,
                            shield=args.shield if shielded else None, progress=sys.stderr.isatty(),
                            repair=args.shield_repair, continuous_repair=args.shield_repair_continuous,
                            leg_brake=None if args.no_leg_brake else LEG_BRAKE,
                            lookahead=lookahead if shielded else None)
        line = (f"{label:>10}: {r['reached']}/{r['episodes']} targets ({100 * r['success_rate']:.1f} %), "
                f"{r['collisions']} collisions, {r['timeouts']} time-outs, {r['brake_steps']} leg-brake steps")
        if shielded:
            p, lay = r["unshielded_paired"], r["interventions_by_layer"]
            line += (f"; {r['interventions']} interventions in {r['decisions']} decisions (properties "
                     f"{lay['properties']}, lookahead {lay['lookahead']}, stop {lay['stop']}), "
                     f"{r['collisions_after_intervention']} collisions within 3 s of one; the same starts "
                     f"unshielded: {p['reached']} targets, {p['collisions']} collisions; collisions the shield "
                     f"caused {r['shield_caused_collisions']}, prevented {r['shield_prevented_collisions']}")
        print(line, flush=True)
    return 0


def _cmd_bench_sitl(args: argparse.Namespace) -> int:
    from aquashield.bench.sitl import run_sitl_bench

    print(run_sitl_bench(args.seconds, args.scenario).table())
    return 0


def _cmd_bench_runtime(args: argparse.Namespace) -> int:
    from aquashield.bench.runtime import run_runtime_bench, table

    print(table(run_runtime_bench(args.cycles, args.verify_timeout, Path(args.policy) if args.policy else None)))
    return 0


def _cmd_bench_bounds(args: argparse.Namespace) -> int:
    from aquashield.bench.bounds import run, table
    from aquashield.policies import model as policy_path
    from aquashield.shield.spec import PROPERTY_DIR

    policy = Path(args.policy) if args.policy else policy_path("discrete")
    if args.properties:
        props = Path(args.properties)
    else:
        from aquashield.runtime.policy import Policy

        props = PROPERTY_DIR / ("paper_discrete.toml" if Policy(policy).discrete else "paper_continuous.toml")
    widths = tuple(_share(w) for w in args.widths.split(","))
    print(table(run(policy, props, widths, args.batch, args.seconds, args.rounds), policy))
    return 0


def _cmd_bench_bracket(args: argparse.Namespace) -> int:
    from aquashield.bench.bracket import run, table
    from aquashield.policies import model as policy_path

    policy = Path(args.policy) if args.policy else policy_path("baselines/rainbow")
    print(table(run(policy, Path(args.out), args.timeout, args.workers)))
    return 0


def _cmd_bench_verify(args: argparse.Namespace) -> int:
    from aquashield.bench.verify import run
    from aquashield.shield.bab import Method

    methods = tuple(Method[m.upper()] for m in args.methods.split(","))
    print(run(args.timeout, args.workers, tuple(args.suites.split(",")), methods, args.only, Path(args.out)))
    return 0


def _cmd_bench_backends(args: argparse.Namespace) -> int:
    from aquashield.bench.backends import POLICY, run

    policy = Path(args.policy) if args.policy else POLICY
    print(run(args.max_depth, args.rounds, args.workers, policy=policy, prop=args.property, address=args.ray_address))
    return 0


def _cmd_bench_collisions(args: argparse.Namespace) -> int:
    from aquashield.bench.collisions import as_json, run, table

    result = run([Path(p) for p in args.policies], tuple(s.strip() for s in args.scenarios.split(",") if s.strip()),
                 args.episodes, args.seeds, args.shield, progress=sys.stderr.isatty(), lookahead=args.lookahead)
    print(as_json(result, args.windows) if args.json else table(result))
    return 0


def _cmd_bench_shield(args: argparse.Namespace) -> int:
    from aquashield.bench.shield import as_json, run, table

    scenarios = {}
    for sc in (s.strip() for s in args.scenarios.split(",") if s.strip()):
        scenarios[sc] = args.varied_seeds if sc == "varied" else args.test_seeds
    result = run([Path(p) for p in args.policies], scenarios, args.episodes,
                 tuple(x.strip() for x in args.layers.split(",") if x.strip()), jobs=args.jobs,
                 progress=sys.stderr.isatty())
    print(as_json(result) if args.json else table(result))
    return 0


def _cmd_bench_index(args: argparse.Namespace) -> int:
    from aquashield.bench.index import run

    print(run(args.queries))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from aquashield.runtime.daemon import RuntimeConfig, run_daemon

    cfg = RuntimeConfig.load(args.config, sysid=args.sysid)
    s = run_daemon(args.mavlink, args.policy, args.shield, cfg, mission=args.mission, signing_key=args.signing_key,
                   log_dir=args.log_dir, lockstep=args.lockstep, duration_s=args.duration,
                   max_cycles=args.max_cycles, exit_when_done=args.exit_when_done, lookahead=args.lookahead)
    return 0 if not s["failsafe_events"] or s["control_cycles"] else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from aquashield.demo import DemoConfig, run_demo

    s = run_demo(DemoConfig.load(args.config, policy=args.policy, scenario=args.scenario,
                                 shield=False if args.no_shield else None, out=args.out, seed=args.seed,
                                 max_minutes=args.max_minutes, targets=args.targets))
    print(s.text())
    print(f"report: {s.out}/report.md, trajectory: {s.out}/trajectory.png")
    return 0


def _window(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a START:END window in seconds, e.g. 20:30") from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"window {text!r} needs 0 <= START < END")
    return a, b


def _param(text: str) -> tuple[str, float]:
    name, _sep, value = text.partition("=")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE, e.g. MAV_GCS_SYSID=42") from None


def _cmd_sitl(args: argparse.Namespace) -> int:
    import dataclasses

    from aquashield.core.mavlink import load_signing_key
    from aquashield.sim_fmu.scenario import load_scenario
    from aquashield.sim_fmu.sitl.params import ParamError
    from aquashield.sim_fmu.sitl.server import SitlConfig, run_sitl

    scenario = load_scenario(args.scenario)
    f = scenario.faults
    changes = {k: v for k, v in (("packet_loss", args.loss), ("delay_s", args.delay), ("jitter_s", args.jitter),
                                 ("lidar_bias_m", args.lidar_bias)) if v is not None}
    if args.gps_dropout:
        changes["gps_dropouts"] = tuple(args.gps_dropout)
    if args.lidar_dropout:
        changes["lidar_dropouts"] = tuple(args.lidar_dropout)
    if args.gps_bias is not None:
        changes["gps_bias_north_m"], changes["gps_bias_east_m"] = args.gps_bias
    if args.ardupilot_json:
        from aquashield.sim_fmu.sitl.json_backend import JsonBackendConfig, run_json_backend

        run_json_backend(JsonBackendConfig(scenario, args.json_port, args.seed, args.duration))
        return 0
    cfg = SitlConfig(scenario=scenario, mavlink=args.mavlink, speed=args.speed, seed=args.seed, sysid=args.sysid,
                     params=dict(args.param or []), faults=dataclasses.replace(f, **changes),
                     tlog=None if args.tlog == "" else Path(args.tlog), duration_s=args.duration,
                     status_every_s=args.status_every, status_file=Path(args.status_file) if args.status_file else None,
                     lockstep_timeout_s=args.lockstep_timeout,
                     signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
                     start=tuple(args.start) if args.start else None, stop_on_collision=args.stop_on_collision)
    try:
        run_sitl(cfg)
    except ParamError as e:
        raise ValueError(f"--param: {e}") from None
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aquashield", description="Safe deployment of deep-RL policies on aquatic drones.")
    sub = p.add_subparsers(dest="command", required=True)
    _add_fmu(sub)
    _add_bench(sub)
    _add_train(sub)
    _add_ship(sub)
    _add_reshield(sub)
    _add_evaluate(sub)
    _add_verify(sub)
    _add_sitl(sub)
    _add_run(sub)
    _add_demo(sub)
    return p


def _add_fmu(sub) -> None:
    """``fmu build`` and ``fmu info``."""
    fmu = sub.add_parser("fmu", help="build and inspect the AquaDrone FMU")
    fsub = fmu.add_subparsers(dest="fmu_command", required=True)
    b = fsub.add_parser("build", help="write AquaDrone.fmu (FMI 2.0 Co-Simulation) for other FMI tools")
    b.add_argument("--out", default="dist", help="output folder (default: dist)")
    b.add_argument("--boats", type=_positive_int, default=1, help="boats per FMU instance (default: 1)")
    b.set_defaults(func=_cmd_fmu_build)
    i = fsub.add_parser("info", help="print the FMU's parameters and per-boat variables")
    i.add_argument("fmu", nargs="?", help="an FMU file (default: the cached build)")
    i.add_argument("--boats", type=_positive_int, default=1, help="boats of the cached build (default: 1)")
    i.set_defaults(func=_cmd_fmu_info)


def _add_bench(sub) -> None:
    """``bench``: the benchmarks, each printing its figures."""
    bench = sub.add_parser("bench", help="benchmarks that print their figures")
    bsub = bench.add_subparsers(dest="bench_command", required=True)
    s = bsub.add_parser("sim", help="simulation throughput: C harness, Python fast path, vector env")
    s.add_argument("--boats", type=_positive_int, default=64, help="boats in the batched runs (default: 64)")
    s.add_argument("--seconds", type=float, default=2.0, help="minimum duration of each measurement (default: 2)")
    s.add_argument("--rounds", type=_positive_int, default=3, help="interleaved rounds, medians reported (default: 3)")
    s.add_argument("--scenario", default="training", help="scenario name or TOML path (default: training)")
    s.set_defaults(func=_cmd_bench_sim)

    bb = bsub.add_parser("bounds", help="sub-boxes bounded per second on one core, by method")
    bb.add_argument("--policy", default=None,
                    help="feed-forward ONNX policy (default: the shipped policies/discrete.onnx)")
    bb.add_argument("--properties", default=None,
                    help="property file whose first box is sampled (default: the paper's for the policy's kind)")
    bb.add_argument("--widths", default="0.25,0.125,0.0625",
                    help="sub-box widths as shares of the property box, comma-separated (default: 0.25,0.125,0.0625)")
    bb.add_argument("--batch", type=_positive_int, default=4096, help="sub-boxes per call (default: 4096)")
    bb.add_argument("--seconds", type=float, default=1.0, help="least duration of each timing (default: 1)")
    bb.add_argument("--rounds", type=_positive_int, default=3, help="timings per figure, the best kept (default: 3)")
    bb.set_defaults(func=_cmd_bench_bounds)

    bk = bsub.add_parser("bracket", help="the violation bracket of a property with 10 fixed and 7 free inputs")
    bk.add_argument("--policy", default=None,
                    help="feed-forward discrete ONNX policy (default: the shipped policies/baselines/rainbow.onnx)")
    bk.add_argument("--timeout", type=float, default=60.0, help="verification seconds (default: 60)")
    bk.add_argument("--workers", type=_positive_int, default=2, help="verifier processes (default: 2)")
    bk.add_argument("--out", default="bench_output/bracket", help="folder for the VNN-LIB file (default: "
                    "bench_output/bracket)")
    bk.set_defaults(func=_cmd_bench_bracket)

    bv = bsub.add_parser("verify", help="completeness on the VNN-COMP suites (ACAS Xu, cartpole)")
    bv.add_argument("--timeout", type=float, default=60.0, help="seconds per instance (default: 60)")
    bv.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default: 2)")
    bv.add_argument("--suites", default="cartpole,acasxu", help="comma-separated suites (default: both)")
    bv.add_argument("--methods", default="interval,symbolic", help="comma-separated methods (default: both)")
    bv.add_argument("--only", help="run only the instances whose network or property file name contains this")
    bv.add_argument("--out", default="bench_output/verify", help="folder for the per-instance CSV files (default: "
                    "bench_output/verify)")
    bv.set_defaults(func=_cmd_bench_verify)
    bt = bsub.add_parser("train", help="the paper's comparison: six algorithms over seeds, curves and IQM table")
    bt.add_argument("--out", default="bench_train", help="output folder (default: bench_train)")
    bt.add_argument("--seeds", type=seed_list, default="0,1,2", help="comma-separated seeds (default: 0,1,2)")
    bt.add_argument("--episodes", type=_positive_int, default=2000, help="episode budget per run (default: 2000)")
    bt.add_argument("--algos", type=_paper_algos, default=PAPER_ALGOS,
                    help=f"comma-separated algorithms (default: {','.join(a.value for a in PAPER_ALGOS)})")
    bt.add_argument("--arch", choices=[a.value for a in Arch], default="mlp", help="network of every run (default mlp)")
    bt.add_argument("--jobs", type=_positive_int, default=2, help="runs at a time (default: 2)")
    bt.add_argument("--verify-timeout", type=float, default=20.0, help="verification seconds per property")
    bt.add_argument("--summary-only", action="store_true", help="summarise the finished runs in --out, train nothing")
    bt.add_argument("--no-verify", action="store_true", help="skip the verification of each run's shipped policy")
    _add_backend(bt, "each run is a Ray task (with its population and verifier); --out on storage every node mounts")
    bt.set_defaults(func=_cmd_bench_train)
    bs = bsub.add_parser("sitl", help="lock-step SITL speed with a trivial controller (simulated s per wall s)")
    bs.add_argument("--seconds", type=float, default=60.0, help="simulated seconds (default: 60)")
    bs.add_argument("--scenario", default="evaluation", help="scenario (default: evaluation)")
    bs.set_defaults(func=_cmd_bench_sitl)
    br = bsub.add_parser("runtime", help="daemon cycle latency (p50/p99/max, split) and memory vs a lock-step SITL")
    br.add_argument("--cycles", type=_positive_int, default=10_000, help="control cycles (default: 10000)")
    br.add_argument("--verify-timeout", type=float, default=20.0, help="seconds per property for the index")
    br.add_argument("--policy", help="an ONNX policy with its index beside it (e.g. policies/discrete.onnx) "
                                     "instead of the hand-written reference policy")
    br.set_defaults(func=_cmd_bench_runtime)
    bb = bsub.add_parser("backends", help="verification throughput (sub-boxes/s): local process pool against Ray")
    bb.add_argument("--max-depth", type=_positive_int, default=12, help="depth of the fixed tree (default: 12)")
    bb.add_argument("--rounds", type=_positive_int, default=3, help="interleaved rounds, medians reported (default: 3)")
    bb.add_argument("--workers", type=_positive_int, default=2, help="processes, batches per round (default: 2)")
    bb.add_argument("--property", type=_non_negative_int, default=0, help="paper_discrete property (default: 0)")
    bb.add_argument("--policy",
                    help="discrete ONNX policy to verify (default: the shipped policies/baselines/rainbow.onnx)")
    bb.add_argument("--ray-address", default=None, help="Ray cluster to join; default: a local Ray instance")
    bb.set_defaults(func=_cmd_bench_backends)
    bc = bsub.add_parser("collisions", help="collision anatomy: how policies collide, from the 3 s before each "
                                            "contact (contact side, motion mode, properties in force)")
    bc.add_argument("policies", nargs="+", help="ONNX policies (with --shield: their index beside each, .shield)")
    bc.add_argument("--scenarios", default="test,varied", help="comma-separated scenarios (default: test,varied)")
    bc.add_argument("--episodes", type=_positive_int, default=300, help="episodes per seed (default: 300)")
    bc.add_argument("--seeds", type=seed_list, default=(0,), help="comma-separated seeds (default: 0)")
    bc.add_argument("--shield", action="store_true", help="fly behind each policy's shield index")
    bc.add_argument("--lookahead", action="store_true", help="fly behind the shield's lookahead layer")
    bc.add_argument("--json", action="store_true", help="print one JSON object")
    bc.add_argument("--windows", action="store_true", help="with --json: each collision's 3 s window, step by step")
    bc.set_defaults(func=_cmd_bench_collisions)
    bs = bsub.add_parser("shield", help="paired flights: each episode unshielded and shielded from the same "
                                        "snapshot; collisions caused and prevented, interventions by layer")
    bs.add_argument("policies", nargs="+", help="ONNX policies (their index beside each, .shield, where there is one)")
    bs.add_argument("--scenarios", default="test,varied", help="comma-separated scenarios (default: test,varied)")
    bs.add_argument("--episodes", type=_positive_int, default=100, help="paired episodes per seed (default: 100)")
    bs.add_argument("--test-seeds", type=seed_list, default=tuple(range(12)),
                    help="seeds of every scenario but varied (default: 0-11)")
    bs.add_argument("--varied-seeds", type=seed_list, default=tuple(range(100, 114)),
                    help="seeds of the varied scenario (default: 100-113)")
    bs.add_argument("--layers", default="properties,lookahead",
                    help="the shield's layers to fly, comma-separated (default: properties,lookahead)")
    bs.add_argument("--jobs", type=_positive_int, default=1, help="worker processes (default: 1)")
    bs.add_argument("--json", action="store_true", help="print one JSON object")
    bs.set_defaults(func=_cmd_bench_shield)
    bi = bsub.add_parser("index", help="shield index query latency on a 1M-leaf index")
    bi.add_argument("--queries", type=_positive_int, default=20000, help="queries of each kind (default: 20000)")
    bi.set_defaults(func=_cmd_bench_index)


def _add_train(sub) -> None:
    """``train``."""
    t = sub.add_parser("train", help="train a policy; write ONNX, checkpoints, metrics and the shield index",
                       description="Epoch = episode; success rate = share of the last 100 episodes that reached "
                                   "the target. Ctrl-C and --resume continue from the last checkpoint.")
    t.add_argument("--algo", required=True, choices=[a.value for a in Algo],
                   help="rainbow/ppo, their GDRL variants grainbow/gppo, or the population-enhanced per/peppo; "
                        "distill: a feed-forward policy fitted to --teacher's actions by DAgger (--student)")
    t.add_argument("--arch", choices=[a.value for a in Arch],
                   help="lstm: 64 ReLU, LSTM 32, 64 ReLU (the paper); mlp: 2 x 64 ReLU (default: lstm; mlp for "
                        "distill, which fits only a feed-forward student)")
    t.add_argument("--seed", type=_non_negative_int, default=0, help="seed of weights and targets (default: 0)")
    t.add_argument("--episodes", type=_positive_int, default=2000, help="episode budget (default: 2000)")
    t.add_argument("--out", required=True, help="output folder")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    t.add_argument("--num-envs", type=_positive_int, default=8, help="boats simulated together (default: 8)")
    t.add_argument("--scenario", default="training", help="training scenario name or TOML (default: training)")
    t.add_argument("--collision-margin", type=_collision_margin, metavar="M",
                   help="in training, count a collision once the hull comes within M metres of an obstacle, on "
                        "the training scenario and the population's tour (default: the scenarios' own, 0)")
    t.add_argument("--leg-brake", action="store_true",
                   help="fly the training episodes with the vehicle's brake before a target more than 60 degrees "
                        "off the bow, as the daemon does (--algo distill only)")
    t.add_argument("--checkpoint-every", type=_positive_int, default=100, help="episodes between checkpoints "
                   "(default: 100)")
    t.add_argument("--best-k", type=_positive_int, default=5, help="best policies kept (default: 5)")
    t.add_argument("--population-every", type=_positive_int, default=50,
                   help="episodes between population phases, G (default: 50)")
    t.add_argument("--children", type=_positive_int, help="population runs: mutated children per phase, N "
                   "(default: 5)")
    t.add_argument("--mut-p", type=_share, metavar="P", help="population runs: probability that a weight is "
                   "mutated (default: 0.2)")
    t.add_argument("--mut-v", type=_non_negative_float, metavar="V", help="population runs: standard deviation "
                   "of the Gaussian mutation (default: 0.15)")
    t.add_argument("--tau", type=_share, help="per, peppo: share of the agent's weights the crossover keeps, "
                   "theta <- tau theta + (1 - tau) theta_best; 1 turns the crossover off (default: 0.6)")
    t.add_argument("--replay-share", type=_share, metavar="S", help="grainbow, per: share of the population's "
                   "evaluation transitions that go into the replay; 0 keeps them out (default: 0.25)")
    t.add_argument("--workers", type=_positive_int, default=2, help="evaluation and verifier processes (default: 2)")
    t.add_argument("--no-verify", action="store_true", help="skip the shield index and report")
    t.add_argument("--verify-timeout", type=float, default=30.0, help="verification seconds per property "
                   "(default: 30)")
    t.add_argument("--teacher", metavar="ONNX", help="ppo, gppo, peppo: a trained discrete policy (policy.onnx "
                   "of a per run, or policies/teacher/discrete.onnx) whose motor commands the learner is pulled "
                   "towards on the states it visits (kickstarting); distill: the policy to distil (required)")
    t.add_argument("--student", choices=[s.value for s in Student],
                   help="distill: the student's action space, motor powers or the 7 steering actions; its labels "
                        "and its loss obey that space's shipped properties (default: continuous)")
    t.add_argument("--certified-weight", type=_non_negative_float, metavar="W", default=None,
                   help="distill: weight of the certified-training loss, a hinge on sound bounds over sub-boxes "
                        "of the property boxes that grow to the whole box (e.g. 1; default: 0, off)")
    t.add_argument("--certified-margin", type=_non_negative_float, metavar="M", default=None,
                   help="distill: by how much the certified loss asks the bounds to clear each property: logits "
                        "for a discrete student (default: 0.5), motor power for a continuous one (default: 0.05)")
    t.add_argument("--progress", action="store_true", help="show the progress bar even when stderr is no terminal")
    _add_backend(t, "the population's individuals and the verifier's batches are Ray tasks")
    t.set_defaults(func=_cmd_train)


def _add_ship(sub) -> None:
    """``ship``."""
    sh = sub.add_parser("ship", help="choose the best of several training runs and install it as a shipped policy",
                        description="Each run's best-k models (or its policy.onnx alone) fly the evaluation "
                                    "scenario's targets; the one that reaches most (ties: higher training success) "
                                    "is verified if it is not the run's verified policy.onnx, sails the unseen test "
                                    "scenario and is installed with its shield index, report and provenance.")
    sh.add_argument("runs", nargs="+", help="finished, verified `aquashield train` output folders")
    sh.add_argument("--name", required=True, choices=SHIPPED_NAMES, help="which shipped policy to replace")
    sh.add_argument("--dest", default="policies", help="policy folder (default: policies)")
    sh.add_argument("--eval-episodes", type=_positive_int, default=36,
                    help="evaluation-scenario episodes per candidate model (default: 36)")
    sh.add_argument("--test-episodes", type=_positive_int, default=300,
                    help="test-scenario episodes, flown unshielded and shielded (default: 300)")
    sh.add_argument("--seed", type=_non_negative_int, default=0, help="seed of both evaluations (default: 0)")
    sh.add_argument("--run-by", help="the command that trained the runs (a benchmark), for the provenance")
    sh.add_argument("--candidates", choices=[c.value for c in Candidates], default="best-k",
                    help="best-k: every model in each run's best/ and its policy.onnx compete (default); "
                         "policy: each run's policy.onnx alone; ensemble: all of them together, one feed-forward "
                         "model whose output is the mean of theirs, verified as one")
    sh.add_argument("--verify-timeout", type=float, default=30.0,
                    help="seconds per property when the chosen model still needs its shield index (default: 30)")
    sh.add_argument("--workers", type=_positive_int, default=2, help="verifier processes (default: 2)")
    sh.add_argument("--min-certified", type=_share, default=0.99, metavar="SHARE",
                    help="the least share of every property's box the verifier must prove safe; a policy below it "
                         "is refused (default: 0.99)")
    sh.add_argument("--allow-uncertified", action="store_true",
                    help="ship a policy below --min-certified anyway; its provenance records it as uncertified")
    sh.set_defaults(func=_cmd_ship)


def _add_reshield(sub) -> None:
    """``reshield``."""
    rs = sub.add_parser("reshield", help="verify a shipped policy again against the current properties and rebuild "
                                         "its shield index",
                        description="The installed model is verified against its family's property file as it is "
                                    "now, flies the unseen test scenario again unshielded and behind the new index, "
                                    "and its index, report and provenance are replaced (the records they replace "
                                    "are kept in the provenance under reshielded.before). The model is unchanged.")
    rs.add_argument("--name", required=True, choices=SHIPPED_NAMES, help="which shipped policy")
    rs.add_argument("--why", required=True, help="why the index is rebuilt, for the provenance")
    rs.add_argument("--dest", default="policies", help="policy folder (default: policies)")
    rs.add_argument("--test-episodes", type=_positive_int, default=300,
                    help="test-scenario episodes, flown unshielded and shielded (default: 300)")
    rs.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the test flights (default: 0)")
    rs.add_argument("--verify-timeout", type=float, default=30.0, help="seconds per property (default: 30)")
    rs.add_argument("--workers", type=_positive_int, default=2, help="verifier processes (default: 2)")
    rs.add_argument("--scenario", default="training",
                    help="the scenario whose episode length bounds a recurrent policy's state: the one it trained on "
                         "(default: training)")
    rs.set_defaults(func=_cmd_reshield)


def _add_evaluate(sub) -> None:
    """``evaluate``."""
    ev = sub.add_parser("evaluate", help="targets reached by an ONNX policy on a scenario, unshielded and shielded",
                        description="The policy flies the scenario's environment through the runtime's Policy, as "
                                    "the shipped policies' provenance measures it. With --shield a second mission "
                                    "flies behind the runtime's shield guard, each of its episodes also flown "
                                    "unshielded from the same snapshot, so that the collisions the shield caused and "
                                    "prevented are counted pair by pair.")
    ev.add_argument("--policy", required=True, help="policy ONNX file")
    ev.add_argument("--shield", default=None, help="its shield index: also fly the episodes shielded (the "
                    "properties and the lookahead layer)")
    ev.add_argument("--scenario", default="test", help="scenario name or TOML (default: test, the unseen one)")
    ev.add_argument("--episodes", type=_positive_int, default=300, help="episodes (default: 300)")
    ev.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the episodes (default: 0)")
    from aquashield.runtime.guard import CONTINUOUS_REPAIRS, REPAIRS  # numpy and the index reader: light imports

    ev.add_argument("--shield-repair", choices=REPAIRS, default="nearest",
                    help="how the shield replaces a discrete policy's forbidden action: nearest, the allowed action "
                         "whose motor command is nearest (the runtime's default); best-q, the allowed action of "
                         "highest Q value")
    ev.add_argument("--shield-repair-continuous", choices=CONTINUOUS_REPAIRS, default="ahead",
                    help="how the shield replaces a continuous policy's forbidden command: ahead, the nearest "
                         "obeying command moved ahead on both motors to the policy's forward power (the runtime's "
                         "default); nearest, the nearest obeying command alone")
    ev.add_argument("--lookahead", action="store_true",
                    help="fly the shield's lookahead layer even without --shield (the properties need the index)")
    ev.add_argument("--no-lookahead", action="store_true",
                    help="fly the shield's properties alone, without its lookahead layer")
    ev.add_argument("--no-leg-brake", action="store_true",
                    help="fly without the vehicle's brake before a new target more than 60 degrees off the bow "
                         "(the runtime's leg_brake_angle_deg; on by default, as the daemon flies)")
    ev.set_defaults(func=_cmd_evaluate)


def _add_verify(sub) -> None:
    """``verify``."""
    v = sub.add_parser("verify", help="prove or refute properties of an ONNX policy; write the shield index",
                       description="Exit codes: 0 holds, 1 violated, 3 unknown, 2 error.")
    v.add_argument("model", help="ONNX model")
    v.add_argument("spec", help=".vnnlib file or decision-property .toml (e.g. shield/properties/paper_discrete.toml)")
    v.add_argument("--timeout", type=float, default=60.0, help="seconds per property (default: 60)")
    v.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default: 2)")
    v.add_argument("--method", choices=["interval", "symbolic"], default="symbolic", help="bound method")
    v.add_argument("--max-depth", type=_positive_int, default=40, help="deepest bisection (default: 40)")
    v.add_argument("--metric", action=argparse.BooleanOptionalAction, default=None,
                   help="explore the whole input box for the violation metric (the bracket of the violated share) "
                        "instead of stopping at the first counterexample (default: on for decision-property files, "
                        "off for VNN-LIB)")
    v.add_argument("--samples", type=_non_negative_int, default=20000,
                   help="points sampled in the unknown volume for the violation estimate, with the metric "
                        "(default: 20000; 0: none)")
    v.add_argument("--state-horizon", type=_positive_int, default=None,
                   help="recurrent policies: longest episode in steps, for a bounded-horizon state box when no "
                        "invariant exists (the AquaDrone scenarios: 600)")
    v.add_argument("--index", help="write the shield index to this file")
    v.add_argument("--report", help="write report.md and violation plots into this folder")
    v.add_argument("--json", action="store_true", help="print one JSON object")
    _add_backend(v, "the batches of sub-boxes are Ray tasks")
    v.set_defaults(func=_cmd_verify)


def _add_sitl(sub) -> None:
    """``sitl``."""
    st = sub.add_parser("sitl", help="serve the FMU boat as a MAVLink 2 vehicle (ArduPilot Rover boat conventions)",
                        description="Software in the loop: the FMU boat behind MAVLink 2 (ardupilotmega dialect), "
                        "as an ArduPilot Rover boat with skid steering (RC1 left, RC3 right paddle).")
    st.add_argument("--scenario", default="evaluation", help="scenario name or TOML path (default: evaluation)")
    st.add_argument("--mavlink", default="udpout:127.0.0.1:14550",
                    help="pymavlink connection URL (default: udpout:127.0.0.1:14550; also udpin:, tcpin:)")
    st.add_argument("--speed", default="realtime", help="realtime, a factor such as 5, or lockstep (TIMESYNC)")
    st.add_argument("--seed", type=int, default=0, help="seed of the sea, sensor noise and faults (default: 0)")
    st.add_argument("--sysid", type=int, default=1, help="MAVLink system id of the vehicle (default: 1)")
    st.add_argument("--param", type=_param, action="append", metavar="NAME=VALUE",
                    help="parameter at start-up, e.g. MAV_GCS_SYSID=42 (repeatable)")
    st.add_argument("--duration", type=float, default=None, help="stop after this many simulated seconds")
    st.add_argument("--tlog", default="sitl.tlog", help="telemetry log path (default: sitl.tlog; '' = none)")
    st.add_argument("--status-every", type=float, default=5.0, help="wall seconds between status lines")
    st.add_argument("--status-file", default=None, help="also write the status as JSON to this file")
    st.add_argument("--lockstep-timeout", type=float, default=30.0,
                    help="lock-step: stop after this many wall seconds without an answer (0 = wait forever)")
    st.add_argument("--loss", type=float, default=None, help="fault: packet loss probability per packet")
    st.add_argument("--delay", type=float, default=None, help="fault: extra packet latency (s)")
    st.add_argument("--jitter", type=float, default=None, help="fault: uniform extra latency up to this (s)")
    st.add_argument("--gps-dropout", type=_window, action="append", metavar="START:END",
                    help="fault: no GPS fix in this window of simulated seconds (repeatable)")
    st.add_argument("--lidar-dropout", type=_window, action="append", metavar="START:END",
                    help="fault: no lidar in this window (repeatable)")
    st.add_argument("--gps-bias", type=float, nargs=2, metavar=("NORTH_M", "EAST_M"), default=None,
                    help="fault: constant GPS position error")
    st.add_argument("--lidar-bias", type=float, default=None, help="fault: constant lidar range error (m)")
    st.add_argument("--signing-key", default=None, help="MAVLink 2 signing key file (32 bytes or 64 hex digits)")
    st.add_argument("--start", type=float, nargs=3, metavar=("NORTH_M", "EAST_M", "HEADING_DEG"), default=None,
                    help="start pose (default: the scenario's)")
    st.add_argument("--stop-on-collision", action="store_true", help="end the run at the first collision")
    st.add_argument("--ardupilot-json", action="store_true",
                    help="serve the boat as ArduPilot SITL's JSON physics backend instead (servo packets on UDP)")
    st.add_argument("--json-port", type=int, default=9002, help="UDP port of the JSON backend (default: 9002)")
    st.set_defaults(func=_cmd_sitl)


def _add_run(sub) -> None:
    """``run``."""
    r = sub.add_parser("run", help="the onboard daemon: MAVLink sensors in, shielded ONNX policy, motor commands out",
                       description="Runs until SIGINT/SIGTERM (or --duration). Identifies as a companion computer; "
                       "the vehicle's MAV_GCS_SYSID must equal --sysid for its RC overrides to be acted on.")
    r.add_argument("--mavlink", default="udpin:0.0.0.0:14550", help="pymavlink URL (default: udpin:0.0.0.0:14550)")
    r.add_argument("--policy", required=True, help="policy ONNX file (the training contract)")
    r.add_argument("--shield", default=None, help="shield index of that policy: the shield's properties, and its "
                   "lookahead layer (omit both to run unshielded)")
    r.add_argument("--lookahead", action="store_true", help="fly the shield's lookahead layer without an index")
    r.add_argument("--mission", default=None, help="targets file (TOML/JSON: targets = [[lat, lon], ...]); "
                   "default: the vehicle's mission")
    r.add_argument("--config", default=None, help="TOML with RuntimeConfig keys (ages, PWM table, ids, ...)")
    r.add_argument("--sysid", type=int, default=None, help="this computer's system id (default 245)")
    r.add_argument("--signing-key", default=None, help="MAVLink 2 signing key (32 bytes or 64 hex digits)")
    r.add_argument("--log-dir", default="runtime_logs", help="tlog, decisions.jsonl, summary.json (default: "
                   "runtime_logs)")
    r.add_argument("--lockstep", action="store_true", help="one cycle per TIMESYNC of a lock-step SITL")
    r.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    r.add_argument("--max-cycles", type=_positive_int, default=None, help="stop after this many cycles")
    r.add_argument("--exit-when-done", action="store_true", help="stop when the last target is reached")
    r.set_defaults(func=_cmd_run)


def _add_demo(sub) -> None:
    """``demo``."""
    d = sub.add_parser("demo", help="the main job: a shielded mission in SITL over MAVLink (SITL and daemon processes)",
                       description="Starts the SITL and the onboard daemon as processes on loopback, uploads the "
                       "scenario's targets with the mission protocol, sails them behind the shield and writes a "
                       "summary, a trajectory plot, the logs and a report.")
    d.add_argument("--config", default=None, help="TOML/JSON with DemoConfig keys; the flags below override it")
    d.add_argument("--policy", default=None, help="discrete or continuous (the shipped trained policies), "
                   "teacher/discrete, baselines/ppo or baselines/rainbow (weak policies of the project's own "
                   "training), reference (hand-written), or an ONNX path (its index: the same name with .shield); "
                   "default: discrete")
    d.add_argument("--scenario", default=None, help="scenario (default: test, unseen in training)")
    d.add_argument("--no-shield", action="store_true", help="the same mission without the shield, to compare")
    d.add_argument("--out", default=None, help="output folder (default: demo_output)")
    d.add_argument("--seed", type=_non_negative_int, default=None, help="seed of the sea and sensors (default: 0)")
    d.add_argument("--max-minutes", type=float, default=None, help="simulated minutes before giving up (default: 15)")
    d.add_argument("--targets", type=_positive_int, default=None,
                   help="mission length when the scenario draws random targets (default: 10)")
    d.set_defaults(func=_cmd_demo)


def _add_backend(p: argparse.ArgumentParser, ray_help: str) -> None:
    from aquashield.core.backend import KINDS

    p.add_argument("--backend", choices=KINDS, default="local",
                   help=f"local: processes on this machine (default); ray: {ray_help} "
                        "(needs pip install 'aquashield[distributed]')")
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster to join (auto, HOST:PORT or ray://HOST:PORT); default: a local Ray instance")


def _backend(args: argparse.Namespace):
    """The chosen backend, connected now when it is Ray: a wrong address fails before the job starts."""
    from aquashield.core.backend import Backend

    backend = Backend(args.backend, args.ray_address)
    if backend.is_ray:
        from aquashield.core.backend import ensure_ray

        ensure_ray(backend.address)
    return backend


def _int_at_least(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < least:
        raise argparse.ArgumentTypeError(f"{value} must be at least {least}")
    return value


def _positive_int(text: str) -> int:
    return _int_at_least(text, 1)


def seed_list(text: str) -> tuple[int, ...]:
    """An argparse type: distinct non-negative integers separated by commas ("0,1,2")."""
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of seeds, e.g. 0,1,2") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: expected distinct non-negative seeds, e.g. 0,1,2")
    return seeds


def _paper_algos(text: str) -> tuple:
    """An argparse type: some of the paper's six algorithms, comma-separated ("per,ppo")."""
    names = [a.strip() for a in text.split(",") if a.strip()]
    known = {a.value: a for a in PAPER_ALGOS}
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: {', '.join(bad) or 'nothing'} not among the paper's "
                                         f"algorithms {', '.join(known)}")
    return tuple(known[n] for n in names)


def _non_negative_int(text: str) -> int:
    return _int_at_least(text, 0)


def _float(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None


def _share(text: str) -> float:
    """An argparse type: a probability or share in [0, 1]."""
    value = _float(text, "a number in [0, 1], e.g. 0.25")
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{value} must lie in [0, 1]")
    return value


def _non_negative_float(text: str) -> float:
    value = _float(text, "a number, e.g. 0.15")
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{value} must be a finite number of at least 0")
    return value


def _collision_margin(text: str) -> float:
    from aquashield.sim_fmu.scenario import ScenarioError, check_collision_margin

    margin = _float(text, "a distance in metres, e.g. 0.3")
    try:
        return check_collision_margin(margin, "M")
    except ScenarioError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


_OUR_PACKAGES = ("aquashield",)


_EXTRAS = {"fmpy": "sim", "gymnasium": "sim", "matplotlib": "sim", "tqdm": "sim", "onnx": "sim", "torch": "train",
           "scipy": "verify", "threadpoolctl": "verify", "ray": "distributed"}
"""The install extra that brings each optional dependency (pyproject.toml)."""


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ModuleNotFoundError as e:
        extra = _EXTRAS.get((e.name or "").split(".")[0])
        if extra is None:
            raise
        print(f"error: aquashield {args.command} needs {e.name}, which the base install (the onboard runtime) "
              f"leaves out; install it with pip install 'aquashield[{extra}]'", file=sys.stderr)
        return 2
    except (ValueError, RuntimeError, FileNotFoundError) as e:
        # Our error types (ScenarioError, FmuError, SpecError, PolicyError, TrainError, ...) all derive from
        # ValueError or RuntimeError and name the value and the fix; a RuntimeError from elsewhere is a bug.
        if isinstance(e, RuntimeError) and type(e).__module__.split(".")[0] not in _OUR_PACKAGES:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

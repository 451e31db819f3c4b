"""``aquashield bench shield``: what the shield changes, from paired flights.

Each policy flies each scenario's episodes for every seed as ``aquashield evaluate`` flies them
behind the shield (:func:`aquashield.sim_fmu.evaluate.evaluate_policy`): every episode is flown
unshielded and shielded from the same snapshot of the simulation. The shield is the runtime's:
the properties of the index beside the policy (``POLICY.shield``, where there is one) and the
lookahead layer with the runtime's default settings. Prints, per policy and scenario: targets,
collisions and time-outs unshielded and shielded with exact (Clopper-Pearson) 95 % intervals,
the shield's interventions by layer, and the collisions it caused and prevented (the prevented
ones split by the layers that acted in their shielded run); with ``--json`` one JSON object.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict
from pathlib import Path

from aquashield.core.backend import LOCAL
from aquashield.core.files import relative
from aquashield.runtime.lookahead import LookaheadConfig
from aquashield.shield.estimate import clopper_pearson

TEST_SEEDS = tuple(range(12))
VARIED_SEEDS = tuple(range(100, 114))
"""The seeds the shipped policies' figures are measured on."""
LAYERS = ("properties", "lookahead")


def _one(policy: str, scenario: str, episodes: int, seed: int, index: str | None, lookahead: dict | None) -> dict:
    from aquashield.sim_fmu.evaluate import evaluate_policy

    look = None if lookahead is None else LookaheadConfig(**lookahead)
    return evaluate_policy(policy, scenario, episodes, seed, shield=index, lookahead=look)


def run(policies: list[Path], scenarios: dict[str, tuple[int, ...]], episodes: int, layers: tuple[str, ...] = LAYERS,
        lookahead: LookaheadConfig | None = None, jobs: int = 1, progress: bool = False) -> dict:
    """Paired flights of every policy on every scenario, ``episodes`` per seed, summed over the
    scenario's seeds; ``layers`` names the shield's layers flown."""
    unknown = set(layers) - set(LAYERS)
    if unknown or not layers:
        raise ValueError(f"shield layers {','.join(sorted(unknown)) or '(none)'}: choose from {','.join(LAYERS)}")
    look = asdict(lookahead or LookaheadConfig()) if "lookahead" in layers else None
    tasks = []
    for policy in policies:
        index = Path(policy).with_suffix(".shield")
        use_index = "properties" in layers and index.is_file()
        if "properties" in layers and not use_index and "lookahead" not in layers:
            raise ValueError(f"{policy} has no index beside it ({index}): build it with `aquashield verify ... "
                             "--index`, or fly the lookahead layer alone (--layers lookahead)")
        for sc, seeds in scenarios.items():
            tasks += [(str(policy), sc, episodes, seed, str(index) if use_index else None, look) for seed in seeds]
    if jobs > 1:
        with LOCAL.executor(jobs) as ex:
            futures = [ex.submit(_one, *t) for t in tasks]
            results = [_wait(f, i, len(tasks), progress) for i, f in enumerate(futures)]
    else:
        results = [_wait_value(_one(*t), i, len(tasks), progress) for i, t in enumerate(tasks)]
    rows: dict[tuple[str, str], list] = {}
    for t, r in zip(tasks, results, strict=True):
        rows.setdefault((t[0], t[1]), []).append((t, r))
    return {"episodes_per_seed": episodes, "scenarios": {k: list(v) for k, v in scenarios.items()},
            "layers": list(layers), "lookahead": look,
            "runs": [_row(policy, sc, items) for (policy, sc), items in rows.items()]}


def _wait(future, i: int, n: int, progress: bool) -> dict:
    return _wait_value(future.result(), i, n, progress)


def _wait_value(result: dict, i: int, n: int, progress: bool) -> dict:
    if progress:
        print(f"[{i + 1}/{n}] {result['episodes']} paired episodes", flush=True)
    return result


def _row(policy: str, scenario: str, items: list) -> dict:
    n = sum(r["episodes"] for _, r in items)
    shielded = {k: sum(r[k] for _, r in items) for k in ("reached", "collisions", "timeouts")}
    free = {k: sum(r["unshielded_paired"][k] for _, r in items) for k in ("reached", "collisions", "timeouts")}
    layers: Counter = Counter()
    prevented_by: Counter = Counter()
    for _, r in items:
        layers.update(r["interventions_by_layer"])
        prevented_by.update(r["prevented_by"])

    def rate(k: int) -> dict:
        lo, hi = clopper_pearson(k, n)
        return {"rate": k / n, "ci95": [lo, hi]}

    return {"policy": policy, "scenario": scenario, "seeds": [t[3] for t, _ in items], "episodes": n,
            "index": items[0][0][4] is not None,
            "unshielded": free | {"success": rate(free["reached"]), "collision": rate(free["collisions"])},
            "shielded": shielded | {"success": rate(shielded["reached"]), "collision": rate(shielded["collisions"])},
            "collision_ratio": shielded["collisions"] / free["collisions"] if free["collisions"] else None,
            "interventions_by_layer": dict(layers), "decisions": sum(r["decisions"] for _, r in items),
            "caused": sum(r["shield_caused_collisions"] for _, r in items),
            "prevented": sum(r["shield_prevented_collisions"] for _, r in items),
            "prevented_by": dict(prevented_by)}


def _pct(d: dict) -> str:
    lo, hi = d["ci95"]
    return f"{100 * d['rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]"


def table(result: dict) -> str:
    seeds = "; ".join(f"{sc} seeds {v[0]}-{v[-1]}" if len(v) > 1 else f"{sc} seed {v[0]}"
                      for sc, v in result["scenarios"].items())
    lines = [f"paired flights, {result['episodes_per_seed']} episodes per seed ({seeds}); shield layers: "
             f"{', '.join(result['layers'])}", ""]
    head = ["policy", "scenario", "episodes", "success unshielded", "success shielded", "collisions unshielded",
            "collisions shielded", "ratio", "time-outs unsh. / sh.", "interventions (properties / lookahead / stop)",
            "caused", "prevented (by layer)"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for r in result["runs"]:
        u, s, lay = r["unshielded"], r["shielded"], r["interventions_by_layer"]
        ratio = "-" if r["collision_ratio"] is None else f"{r['collision_ratio']:.2f}"
        by = ", ".join(f"{k} {v}" for k, v in sorted(r["prevented_by"].items()))
        cells = [relative(r["policy"]), r["scenario"], r["episodes"], _pct(u["success"]), _pct(s["success"]),
                 f"{u['collisions']} ({_pct(u['collision'])})", f"{s['collisions']} ({_pct(s['collision'])})", ratio,
                 f"{u['timeouts']} / {s['timeouts']}",
                 f"{lay.get('properties', 0)} / {lay.get('lookahead', 0)} / {lay.get('stop', 0)}",
                 r["caused"], f"{r['prevented']}" + (f" ({by})" if by else "")]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def as_json(result: dict) -> str:
    return json.dumps(result, indent=1)

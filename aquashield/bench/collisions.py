"""``aquashield bench collisions``: how policies collide, from the seconds before each contact.

Each policy flies the scenarios' episodes unshielded (or with ``--shield``, behind the index
beside it) as ``aquashield evaluate`` flies them; every collision is described by
:mod:`aquashield.sim_fmu.anatomy` (where the hull met the obstacle, how the boat was moving,
whether a property's precondition held in the window). Prints one table per policy and
scenario, and with ``--json`` one JSON object.
"""

from __future__ import annotations

import json
from pathlib import Path

from aquashield.core.files import relative
from aquashield.runtime.lookahead import LookaheadConfig
from aquashield.sim_fmu.anatomy import Contact, Mode, collision_anatomy, summary


def run(policies: list[Path], scenarios: tuple[str, ...] = ("test", "varied"), episodes: int = 300,
        seeds: tuple[int, ...] = (0,), shielded: bool = False, window_s: float = 3.0,
        progress: bool = False, lookahead: bool = False) -> dict:
    """The anatomy of every (policy, scenario) pair, summed over ``seeds``; the described
    collisions under ``collisions``."""
    out: dict = {"episodes_per_seed": episodes, "seeds": list(seeds), "shielded": shielded, "lookahead": lookahead,
                 "runs": []}
    look = LookaheadConfig() if lookahead else None
    for policy in policies:
        index = Path(policy).with_suffix(".shield") if shielded else None
        if shielded and not index.is_file():
            raise ValueError(f"--shield: {policy} has no index beside it ({index}); build it with "
                             "`aquashield verify ... --index`")
        for sc in scenarios:
            results = [collision_anatomy(policy, sc, episodes, seed, shield=index, window_s=window_s,
                                         progress=progress, lookahead=look) for seed in seeds]
            row = {"policy": str(policy), "scenario": results[0]["scenario"],
                   **{k: sum(r[k] for r in results) for k in ("reached", "collisions", "timeouts")},
                   **summary(results),
                   "collisions_described": [c.as_json() for r in results for c in r["collisions_described"]]}
            out["runs"].append(row)
    return out


def table(result: dict) -> str:
    modes, contacts = [m.value for m in Mode], [c.value for c in Contact]
    layers = [n for n, on in (("index", result["shielded"]), ("lookahead", result.get("lookahead"))) if on]
    lines = [f"collision anatomy, {'shielded (' + ', '.join(layers) + ')' if layers else 'unshielded'}, "
             f"{result['episodes_per_seed']} episodes x seeds {','.join(map(str, result['seeds']))}; "
             "the last 3 s before each contact", ""]
    head = ["policy", "scenario", "targets", "collisions", "time-outs", *modes, *(f"contact {c}" for c in contacts),
            "a property in force", "front ray < 3.5 m", "remembered by the lookahead"]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for r in result["runs"]:
        cells = [relative(r["policy"]), r["scenario"], r["reached"], r["collisions"], r["timeouts"],
                 *(r["by_mode"][m] for m in modes), *(r["by_contact"][c] for c in contacts),
                 r["property_in_force"], r["front_ray_within_3_5_m"],
                 r["remembered"] if result.get("lookahead") else "-"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def as_json(result: dict, with_windows: bool = False) -> str:
    """The result as one JSON object (the collisions' windows only with ``with_windows``)."""
    if not with_windows:
        result = {**result, "runs": [{k: v for k, v in r.items() if k != "collisions_described"}
                                     | {"collisions_described": [{k: v for k, v in c.items() if k != "window"}
                                                                 for c in r["collisions_described"]]}
                                     for r in result["runs"]]}
    return json.dumps(result)

"""``aquashield verify``: one model, one property file, results, index and report.

Exit codes: 0 every property holds, 1 some property is violated, 3 some property is
unknown (none violated), 2 error (bad model, property or arguments).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aquashield.core.backend import LOCAL, Backend
from aquashield.core.files import atomic_path, write_atomic
from aquashield.core.index import write_index
from aquashield.shield.bab import Label, Method, Outcome, Result, ort_confirmer, verify
from aquashield.shield.estimate import estimate_violation
from aquashield.shield.network import Network, load_onnx
from aquashield.shield.spec import Spec, load_spec

EXIT = {Outcome.HOLDS: 0, Outcome.VIOLATED: 1, Outcome.UNKNOWN: 3}


@dataclass(frozen=True)
class VerifyConfig:
    model: Path
    """ONNX model."""
    spec: Path
    """A .vnnlib file or a decision-property .toml file."""
    timeout_s: float = 60.0
    """Time budget per property."""
    workers: int = 2
    """Worker processes for sub-box batches."""
    method: Method = Method.SYMBOLIC
    """Bound method: interval or symbolic (back-substituted linear relaxation)."""
    max_depth: int = 40
    """Deepest bisection; deeper unknown boxes stay unknown."""
    index: Path | None = None
    """Where to write the shield index (None: no index)."""
    report: Path | None = None
    """Folder for report.md and violations.png (None: no report)."""
    metric: bool | None = None
    """Explore the whole box for the violation metric instead of stopping at the first
    counterexample; None = yes for decision properties, no for VNN-LIB."""
    state_horizon: int | None = None
    """Longest episode in steps, for the bounded-horizon state box of recurrent policies
    when no invariant exists (:func:`aquashield.shield.invariant.state_invariant`)."""
    samples: int = 20000
    """Points sampled in the unknown leaves for the violation estimate (0: none); only
    with the metric."""
    backend: Backend = LOCAL
    """Where the sub-box batches run (local processes or Ray tasks)."""


def result_json(res: Result) -> dict:
    return {"property": res.spec, "result": res.outcome.name.lower(), "violation_lower": res.violation_lower,
            "violation_upper": res.violation_upper, "counterexample": res.counterexample, "boxes": res.boxes,
            "seconds": round(res.seconds, 3), "method": res.method, "decided_by": res.decided_by,
            "timed_out": res.timed_out,
            "violation_estimate": None if res.estimate is None else res.estimate.as_json()}


def run_verify(cfg: VerifyConfig, progress: bool = False) -> tuple[list[tuple[Spec, Result]], Network, list[str]]:
    net = load_onnx(cfg.model)
    notes: list[str] = []
    n_out = net.output_size()
    specs = load_spec(cfg.spec, None, n_out)
    metric = cfg.metric if cfg.metric is not None else cfg.spec.suffix == ".toml"
    results = []
    for spec in specs:
        spec, note = extend_with_state_invariant(net, spec, cfg.state_horizon)
        if note:
            notes.append(note)
        if spec.boxes[0][0].size != net.input_size:
            from aquashield.shield.spec import SpecError

            raise SpecError(f"{cfg.spec}: property {spec.name} has {spec.boxes[0][0].size} inputs, "
                            f"the network {net.input_size}")
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=100, desc=f"verify {spec.name}", unit="% decided", file=sys.stderr,
                       bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}")

        def tick(frac: float, bar=bar) -> None:
            if bar is not None:
                bar.n = round(100 * frac, 1)
                bar.refresh()

        res = verify(net, spec, cfg.method, cfg.timeout_s, cfg.max_depth, workers=cfg.workers,
                     stop_at_counterexample=not metric, confirm=ort_confirmer(cfg.model, spec, net.inputs),
                     progress=tick, backend=cfg.backend)
        if bar is not None:
            bar.close()
        if metric and cfg.samples > 0:
            res.estimate = estimate_violation(net, spec, res, cfg.samples)
        results.append((spec, res))
    if cfg.index is not None:
        write_index(cfg.index, net.sha256, results)
    if cfg.report is not None:
        write_report(cfg.report, cfg, net, results, notes)
    return results, net, notes


def extend_with_state_invariant(net: Network, spec: Spec, horizon: int | None = None) -> tuple[Spec, str | None]:
    """For a recurrent policy whose property constrains only the observation, appends a
    sound invariant box of the recurrent state (see :func:`aquashield.shield.invariant.state_invariant`)."""
    n_obs = spec.boxes[0][0].size
    if n_obs == net.input_size or not net.recurrent:
        return spec, None
    from aquashield.shield.invariant import state_invariant

    boxes, notes = [], []
    for lo, hi in spec.boxes:
        slo, shi, note = state_invariant(net, lo, hi, horizon=horizon)
        boxes.append((np.concatenate([lo, slo]), np.concatenate([hi, shi])))
        notes.append(note)
    return (Spec(spec.name, tuple(boxes), spec.clauses, spec.n_outputs, spec.forbidden_actions),
            f"{spec.name}: {notes[0]}")


def write_report(folder: Path, cfg: VerifyConfig, net: Network, results: list[tuple[Spec, Result]],
                 notes: list[str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lines = [f"# Verification report: {cfg.model.name}", "",
             f"- model: `{cfg.model}` (SHA-256 `{net.sha256}`)",
             f"- properties: `{cfg.spec}`",
             f"- method: {cfg.method.name.lower()}, budget {cfg.timeout_s:g} s per property, "
             f"max depth {cfg.max_depth}, {cfg.workers} worker(s) ({cfg.backend.kind} backend)", "",
             "| property | result | violation (proven) | violation (upper bound) | unknown share | "
             "sampled estimate (95 % CI) | boxes holds / violated / unknown | seconds |",
             "|---|---|---:|---:|---:|---:|---|---:|"]
    for spec, res in results:
        b = res.boxes
        lines.append(f"| {spec.name} | {res.outcome.name.lower()} | {100 * res.violation_lower:.2f} % | "
                     f"{100 * res.violation_upper:.2f} % | {100 * (res.violation_upper - res.violation_lower):.2f} % | "
                     f"{_estimate_text(res)} | {b['holds']} / {b['violated']} / {b['unknown']} | {res.seconds:.1f} |")
    lines += ["", "The violation is the share of the input box's volume (over its non-degenerate inputs) that is "
              "proven to violate the property (lower bound) or not proven safe (upper bound, the paper's metric). "
              "The sampled estimate adds the violating share of points drawn uniformly in the unknown leaves "
              "(exact Clopper-Pearson interval): a statistical figure beside the proof, not a proof."]
    if notes:
        lines += ["", "## Recurrent state", "", *[f"- {n}" for n in notes]]
    pngs = []
    for spec, res in results:
        png = plot_violations(folder / f"violations_{spec.name}.png", spec, res)
        if png is not None:
            pngs.append(png)
            lines += ["", f"![{spec.name}]({png.name})"]
    text = "\n".join(lines) + "\n"
    write_atomic(folder / "report.md", text)
    return folder / "report.md"


def _estimate_text(res: Result) -> str:
    e = res.estimate
    if e is None:
        return "-"
    return f"{100 * e.value:.3f} % ({100 * e.ci_low:.3f} .. {100 * e.ci_high:.3f}, n = {e.samples})"


def plot_violations(path: Path, spec: Spec, res: Result) -> Path | None:
    """Violated and unknown leaves projected on the two inputs split most often."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    tree = res.tree
    dims = [d for d, lab in zip(tree.dim, tree.label, strict=True) if lab == int(Label.SPLIT)]
    if not dims:
        return None
    counts = np.bincount(dims, minlength=tree.lo[0].size)
    a, b = (int(i) for i in np.argsort(-counts)[:2]) if (counts > 0).sum() >= 2 else (int(np.argmax(counts)), 0)
    fig = Figure(figsize=(6, 5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colours = {Label.VIOLATED: "#d62828", Label.UNKNOWN: "#f4a261"}
    alpha = 0.8 if tree.lo[0].size <= 2 else 0.15  # projections of higher-dimensional leaves overlap
    quads: dict[Label, list] = {lab: [] for lab in colours}
    for _, lo, hi, lab in tree.leaves():
        if lab in colours:
            quads[lab].append(((lo[a], lo[b]), (hi[a], lo[b]), (hi[a], hi[b]), (lo[a], hi[b])))
    for lab, polys in quads.items():  # one collection per label: fast with 10^5 leaves
        if polys:
            ax.add_collection(PolyCollection(polys, facecolors=colours[lab], edgecolors="none", alpha=alpha))
    lo0, hi0 = tree.lo[0], tree.hi[0]
    ax.set_xlim(lo0[a], hi0[a] if hi0[a] > lo0[a] else lo0[a] + 1)
    ax.set_ylim(lo0[b], hi0[b] if hi0[b] > lo0[b] else lo0[b] + 1)
    ax.set_xlabel(f"input {a}")
    ax.set_ylabel(f"input {b}")
    for lab, col in colours.items():
        ax.add_patch(Rectangle((0, 0), 0, 0, fc=col, label=lab.name.lower()))
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{spec.name}: violated and unknown regions (white: holds), projected on the two most split "
                 "inputs", fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def main_verify(cfg: VerifyConfig, as_json: bool) -> int:
    results, _, notes = run_verify(cfg, progress=not as_json and sys.stderr.isatty())
    outcomes = [res.outcome for _, res in results]
    overall = (Outcome.VIOLATED if Outcome.VIOLATED in outcomes else
               Outcome.UNKNOWN if Outcome.UNKNOWN in outcomes else Outcome.HOLDS)
    if as_json:
        if len(results) == 1:
            obj = result_json(results[0][1])
        else:
            per = [result_json(r) for _, r in results]
            obj = {"result": overall.name.lower(),
                   "violation_lower": max(p["violation_lower"] for p in per),
                   "violation_upper": max(p["violation_upper"] for p in per),
                   "counterexample": next((p["counterexample"] for p in per if p["counterexample"]), None),
                   "boxes": {k: sum(p["boxes"][k] for p in per) for k in ("holds", "violated", "unknown")},
                   "seconds": round(sum(p["seconds"] for p in per), 3), "method": cfg.method.name.lower(),
                   "properties": per}
        if notes:
            obj["recurrent_state"] = notes
        print(json.dumps(obj))
    else:
        for spec, res in results:
            print(f"{spec.name}: {res.outcome.name.lower()}  violation {100 * res.violation_lower:.2f} % .. "
                  f"{100 * res.violation_upper:.2f} %  boxes {res.boxes}  {res.seconds:.1f} s")
            if res.estimate is not None and res.estimate.samples:
                print(f"  sampled estimate {_estimate_text(res)}")
            if res.counterexample is not None:
                print(f"  counterexample: {np.array2string(np.array(res.counterexample), precision=6)}")
        for n in notes:
            print(f"recurrent state: {n}")
        if cfg.index is not None:
            print(f"index written to {cfg.index}")
        if cfg.report is not None:
            print(f"report written to {cfg.report / 'report.md'}")
    return EXIT[overall]

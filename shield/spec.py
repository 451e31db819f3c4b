"""Safety properties in one internal form, read from VNN-LIB or decision-property files.

A :class:`Spec` is the *unsafe set* of VNN-LIB: an input region (a union of boxes) and an
output condition in disjunctive normal form over linear constraints ``c . y <= d``. A
point of the region whose output satisfies every constraint of some clause is a
counterexample; the property holds when there is none.

Decision properties (the paper's "rational decision" properties) are data files
(TOML) with an input box and either the set of forbidden actions of a value-based
policy (violated where the argmax lies in the set; ties count as violations) or linear
violation conditions on continuous outputs. ``shield/properties/`` ships the paper's
three properties for both action spaces.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PROPERTY_DIR = Path(__file__).parent / "properties"


class SpecError(ValueError):
    """A property file is malformed or outside the supported subset; the message says where."""


@dataclass(frozen=True)
class Clause:
    """Conjunction of ``C @ y <= d`` (one row per constraint)."""

    C: np.ndarray
    d: np.ndarray


@dataclass(frozen=True)
class Spec:
    name: str
    boxes: tuple[tuple[np.ndarray, np.ndarray], ...]
    """Input region: union of boxes (lo, hi), each of the network's input size."""
    clauses: tuple[Clause, ...]
    """Unsafe output condition: any clause satisfied means a counterexample."""
    n_outputs: int
    forbidden_actions: tuple[int, ...] = ()
    """For argmax decision properties: the actions the property forbids (else empty)."""

    def stacked(self) -> tuple[np.ndarray, np.ndarray, list[slice]]:
        """All constraints as one (K, m) matrix and (K,) vector, with each clause's rows."""
        rows, start = [], 0
        for c in self.clauses:
            rows.append(slice(start, start + len(c.d)))
            start += len(c.d)
        return np.vstack([c.C for c in self.clauses]), np.concatenate([c.d for c in self.clauses]), rows

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Which inputs (B, n) lie in the input region (the union of the boxes)."""
        x = np.atleast_2d(x)
        inside = np.zeros(x.shape[0], bool)
        for lo, hi in self.boxes:
            inside |= ((x >= lo) & (x <= hi)).all(axis=1)
        return inside

    def is_counterexample(self, y: np.ndarray) -> np.ndarray:
        """Which outputs (B, m) satisfy the unsafe condition."""
        y = np.atleast_2d(y)
        hit = np.zeros(y.shape[0], bool)
        for c in self.clauses:
            hit |= (y @ c.C.T <= c.d).all(axis=1)
        return hit

    def text(self) -> str:
        """A stable textual form of the property (for hashing into the index header)."""
        parts = [self.name, str(self.n_outputs)]
        for lo, hi in self.boxes:
            parts.append("box " + " ".join(f"[{a!r},{b!r}]" for a, b in zip(lo, hi, strict=True)))
        for c in self.clauses:
            parts.append("clause " + ";".join(f"{row.tolist()}<={v!r}" for row, v in zip(c.C, c.d, strict=True)))
        return "\n".join(parts)

    def sha256(self) -> str:
        """SHA-256 of :meth:`text`: the property's identity in an index header and a provenance."""
        return hashlib.sha256(self.text().encode()).hexdigest()


# ---------------------------------------------------------------------- VNN-LIB
_TOKEN = re.compile(r"\(|\)|[^\s()]+")


def _parse_sexprs(text: str, where: str) -> list:
    text = "\n".join(line.split(";", 1)[0] for line in text.splitlines())
    stack: list[list] = [[]]
    for tok in _TOKEN.findall(text):
        if tok == "(":
            stack.append([])
        elif tok == ")":
            if len(stack) == 1:
                raise SpecError(f"{where}: unbalanced ')'")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok)
    if len(stack) != 1:
        raise SpecError(f"{where}: {len(stack) - 1} unclosed '('")
    return stack[0]


_VAR = re.compile(r"^([XY])_(\d+)$")


def _linear(term, nx: int, ny: int, where: str) -> tuple[np.ndarray, float]:
    """A term as (coefficients over [X; Y], constant)."""
    coef = np.zeros(nx + ny)
    if isinstance(term, str):
        m = _VAR.match(term)
        if m:
            idx = int(m.group(2)) + (nx if m.group(1) == "Y" else 0)
            if (m.group(1) == "X" and int(m.group(2)) >= nx) or (m.group(1) == "Y" and int(m.group(2)) >= ny):
                raise SpecError(f"{where}: {term} is not declared")
            coef[idx] = 1.0
            return coef, 0.0
        try:
            return coef, float(term)
        except ValueError:
            raise SpecError(f"{where}: unknown symbol {term!r}") from None
    op, args = term[0], term[1:]
    parts = [_linear(a, nx, ny, where) for a in args]
    if op == "+":
        return sum(p[0] for p in parts), sum(p[1] for p in parts)
    if op == "-":
        if len(parts) == 1:
            return -parts[0][0], -parts[0][1]
        return parts[0][0] - sum(p[0] for p in parts[1:]), parts[0][1] - sum(p[1] for p in parts[1:])
    if op == "*":
        const = [p for p in parts if not p[0].any()]
        var = [p for p in parts if p[0].any()]
        if len(var) > 1:
            raise SpecError(f"{where}: non-linear term {term}")
        k = math.prod(p[1] for p in const)
        return (var[0][0] * k, var[0][1] * k) if var else (coef, k)
    raise SpecError(f"{where}: unsupported operator {op!r} in a term")


def _dnf(expr, nx: int, ny: int, where: str) -> list[list[tuple[np.ndarray, float]]]:
    """A formula as a list of clauses of atoms ``a . [X; Y] <= b``."""
    if not isinstance(expr, list) or not expr:
        raise SpecError(f"{where}: expected a formula, got {expr!r}")
    op = expr[0]
    if op == "and":
        result: list[list] = [[]]
        for sub in expr[1:]:
            result = [a + b for a, b in itertools.product(result, _dnf(sub, nx, ny, where))]
        return result
    if op == "or":
        return [c for sub in expr[1:] for c in _dnf(sub, nx, ny, where)]
    if op in ("<=", ">=", "<", ">") and len(expr) == 3:
        (ca, ka), (cb, kb) = _linear(expr[1], nx, ny, where), _linear(expr[2], nx, ny, where)
        if op in ("<=", "<"):
            return [[(ca - cb, kb - ka)]]
        return [[(cb - ca, ka - kb)]]
    raise SpecError(f"{where}: unsupported formula {op!r}; the VNN-COMP subset uses and, or, <=, >=")


def load_vnnlib(path: str | Path, n_inputs: int | None = None, n_outputs: int | None = None) -> Spec:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SpecError(f"property file {path} does not exist") from None
    forms = _parse_sexprs(text, str(path))
    xs, ys, asserts = set(), set(), []
    for f in forms:
        if not isinstance(f, list) or not f:
            raise SpecError(f"{path}: stray token {f!r}")
        if f[0] == "declare-const":
            m = _VAR.match(f[1]) if len(f) == 3 else None
            if not m or f[2] != "Real":
                raise SpecError(f"{path}: unsupported declaration {f}; use (declare-const X_i Real)")
            (xs if m.group(1) == "X" else ys).add(int(m.group(2)))
        elif f[0] == "assert" and len(f) == 2:
            asserts.append(f[1])
        else:
            raise SpecError(f"{path}: unsupported command {f[0]!r}")
    nx, ny = len(xs), len(ys)
    if xs != set(range(nx)) or ys != set(range(ny)) or not nx or not ny:
        raise SpecError(f"{path}: declare X_0..X_n and Y_0..Y_m without gaps")
    if n_inputs is not None and nx != n_inputs:
        raise SpecError(f"{path}: declares {nx} inputs but the network has {n_inputs}")
    if n_outputs is not None and ny != n_outputs:
        raise SpecError(f"{path}: declares {ny} outputs but the network has {n_outputs}")
    input_parts, output_parts = [], []
    for a in asserts:
        dnf = _dnf(a, nx, ny, str(path))
        atoms = [atom for clause in dnf for atom in clause]
        uses_x = any(atom[0][:nx].any() for atom in atoms)
        uses_y = any(atom[0][nx:].any() for atom in atoms)
        if uses_x and uses_y:
            raise SpecError(f"{path}: an assertion mixes inputs and outputs; not supported")
        (output_parts if uses_y else input_parts).append(dnf)
    boxes = []
    for combo in itertools.product(*input_parts):
        lo, hi = np.full(nx, -np.inf), np.full(nx, np.inf)
        for atom_coef, bound in (atom for clause in combo for atom in clause):
            nz = np.flatnonzero(atom_coef[:nx])
            if len(nz) != 1:
                raise SpecError(f"{path}: input constraints must bound one variable each")
            a = atom_coef[nz[0]]
            if a > 0:
                hi[nz[0]] = min(hi[nz[0]], bound / a)
            else:
                lo[nz[0]] = max(lo[nz[0]], bound / a)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise SpecError(f"{path}: input X_{int(np.flatnonzero(~np.isfinite(lo + hi))[0])} is not bounded")
        if (lo <= hi).all():
            boxes.append((lo, hi))
    clauses = []
    for combo in itertools.product(*output_parts):
        atoms = [atom for clause in combo for atom in clause]
        clauses.append(Clause(np.array([a[0][nx:] for a in atoms]), np.array([a[1] for a in atoms])))
    if not clauses:
        raise SpecError(f"{path}: no output condition asserted")
    return Spec(path.stem, tuple(boxes), tuple(clauses), ny)


# --------------------------------------------------------- decision properties
def argmax_clauses(forbidden: list[int], n_outputs: int) -> tuple[Clause, ...]:
    """The unsafe set "argmax in forbidden": for some j in it, y_k - y_j <= 0 for all others."""
    allowed = [k for k in range(n_outputs) if k not in forbidden]
    if not forbidden or not allowed:
        raise SpecError(f"forbidden actions {forbidden} must be a non-empty strict subset of 0..{n_outputs - 1}")
    out = []
    for j in forbidden:
        C = np.zeros((len(allowed), n_outputs))
        for r, k in enumerate(allowed):
            C[r, k], C[r, j] = 1.0, -1.0
        out.append(Clause(C, np.zeros(len(allowed))))
    return tuple(out)


def load_decision_properties(path: str | Path) -> list[Spec]:
    """Reads a decision-property TOML file (see ``shield/properties/*.toml``)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"property file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not valid TOML ({e})") from None
    props = data.get("property")
    if not isinstance(props, list) or not props:
        raise SpecError(f"{path}: expected [[property]] tables")
    n_out = data.get("outputs")
    if not isinstance(n_out, int) or n_out < 1:
        raise SpecError(f"{path}: 'outputs' (the number of network outputs) must be a positive integer")
    specs = []
    for i, p in enumerate(props):
        where = f"{path}: property[{i}] ({p.get('name', '?')})"
        unknown = set(p) - {"name", "description", "lower", "upper", "forbidden_actions", "violation"}
        if unknown:
            raise SpecError(f"{where}: unknown key(s) {sorted(unknown)}")
        lo, hi = np.asarray(p.get("lower", []), float), np.asarray(p.get("upper", []), float)
        if lo.shape != hi.shape or lo.ndim != 1 or not lo.size or (lo > hi).any():
            raise SpecError(f"{where}: 'lower' and 'upper' must be equal-length lists with lower <= upper")
        forbidden: tuple[int, ...] = ()
        if "forbidden_actions" in p:
            forbidden = tuple(int(a) for a in p["forbidden_actions"])
            clauses = argmax_clauses(list(forbidden), n_out)
        elif "violation" in p:
            clauses = tuple(_violation_clause(v, n_out, where) for v in p["violation"])
        else:
            raise SpecError(f"{where}: give 'forbidden_actions' or 'violation'")
        specs.append(Spec(str(p.get("name", f"property{i}")), ((lo, hi),), clauses, n_out, forbidden))
    return specs


def _violation_clause(v: dict, n_out: int, where: str) -> Clause:
    try:
        rows = [np.asarray(c["coefficients"], float) for c in v["all_of"]]
        d = np.asarray([float(c["at_most"]) for c in v["all_of"]])
    except (KeyError, TypeError):
        raise SpecError(f"{where}: each violation is {{all_of = [{{coefficients = [...], at_most = d}}]}}") from None
    if any(r.shape != (n_out,) for r in rows):
        raise SpecError(f"{where}: violation coefficients must have {n_out} entries")
    return Clause(np.vstack(rows), d)


def load_spec(path: str | Path, n_inputs: int | None = None, n_outputs: int | None = None) -> list[Spec]:
    """VNN-LIB (``.vnnlib``) or decision-property (``.toml``) file -> specs."""
    path = Path(path)
    if path.suffix == ".vnnlib":
        return [load_vnnlib(path, n_inputs, n_outputs)]
    if path.suffix == ".toml":
        specs = load_decision_properties(path)
        for s in specs:
            if n_inputs is not None and s.boxes[0][0].size != n_inputs:
                raise SpecError(f"{path}: property {s.name} has {s.boxes[0][0].size} inputs, network {n_inputs}")
            if n_outputs is not None and s.n_outputs != n_outputs:
                raise SpecError(f"{path}: property {s.name} is for {s.n_outputs} outputs, network {n_outputs}")
        return specs
    raise SpecError(f"{path}: unknown property format; use .vnnlib or a decision-property .toml")

"""Builds the AquaDrone FMU: generated interface, compiled binary, zipped archive.

The build is reproducible: the same sources, boat count and compiler give the same
``modelDescription.xml``, the same GUID and the same archive bytes (zip entries carry
a fixed timestamp). Built FMUs are cached under ``$AQUASHIELD_CACHE`` (default
``~/.cache/aquashield``) keyed by a hash of everything that goes into them, and each
cache entry is written atomically (built in a temporary folder, then renamed).
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape

import fmpy

from aquashield.sim_fmu import layout as L  # noqa: N812 (the layout table reads best as L.X)

MODEL_IDENTIFIER = "AquaDrone"
MODEL_VERSION = "1.0.0"
CSRC = Path(__file__).parent / "csrc"
MODEL_SOURCES = ("aq_model.c", "aq_fmi2.c")
MODEL_HEADERS = ("aq_model.h",)
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-fno-math-errno", "-Wall", "-Wextra")
_ZIP_DATE = (2020, 1, 1, 0, 0, 0)

UNITS = {
    "m": '<BaseUnit m="1"/>',
    "s": '<BaseUnit s="1"/>',
    "m/s": '<BaseUnit m="1" s="-1"/>',
    "rad": '<BaseUnit rad="1"/><DisplayUnit name="deg" factor="57.29577951308232"/>',
    "rad/s": '<BaseUnit s="-1" rad="1"/><DisplayUnit name="deg/s" factor="57.29577951308232"/>',
    "deg": '<BaseUnit rad="1" factor="0.017453292519943295"/>',
    "Hz": '<BaseUnit s="-1"/>',
    "kg": '<BaseUnit kg="1"/>',
}


class BuildError(RuntimeError):
    """The FMU could not be built; the message carries the compiler's output."""


def fmi_headers_dir() -> Path:
    """The FMI 2.0 headers shipped with the installed FMPy."""
    return Path(fmpy.__file__).parent / "c-code"


def cache_root() -> Path:
    return Path(os.environ.get("AQUASHIELD_CACHE", Path.home() / ".cache" / "aquashield"))


def _fmt(x: float) -> str:
    return repr(float(x)) if not float(x).is_integer() else f"{x:.1f}"


def _xml_attr(v: L.Variable, attr: str, value: float | None) -> str:
    if value is None:
        return ""
    if v.type is L.VarType.INTEGER:
        return f' {attr}="{int(value)}"'
    return f' {attr}="{float(value)!r}"'


def model_description(lay: L.Layout, guid: str) -> str:
    """The ``modelDescription.xml`` text for a layout (FMI 2.0 Co-Simulation)."""
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        '<fmiModelDescription fmiVersion="2.0" modelName="AquaDrone"',
        f'  guid="{guid}" version="{MODEL_VERSION}" author="AquaShield"',
        f'  description="Batch of {lay.n_boats} twin-hull aquatic drones (Otter-class, 3 DOF Fossen model)'
        ' in a JONSWAP sea with drifting sea state, current, obstacles, 15-ray lidar, GPS and compass"',
        '  generationTool="aquashield sim_fmu.build" variableNamingConvention="structured"'
        ' numberOfEventIndicators="0">',
        f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="true"'
        ' canInterpolateInputs="false" maxOutputDerivativeOrder="0" canGetAndSetFMUstate="true"'
        ' canSerializeFMUstate="true" providesDirectionalDerivative="false">',
        "    <SourceFiles>",
        *[f'      <File name="{name}"/>' for name in MODEL_SOURCES],
        "    </SourceFiles>",
        "  </CoSimulation>",
        "  <UnitDefinitions>",
        *[f'    <Unit name="{escape(u)}">{body}</Unit>' for u, body in UNITS.items()],
        "  </UnitDefinitions>",
        '  <DefaultExperiment startTime="0.0" stopTime="60.0" stepSize="0.1"/>',
        "  <ModelVariables>",
    ]
    outputs: list[int] = []
    for index, (vr, v) in enumerate(lay.variables(), start=1):
        caus = v.causality.value
        if v.causality is L.Causality.PARAMETER:
            var = ' variability="fixed" initial="exact"'
        elif v.causality is L.Causality.INPUT:
            disc = v.discrete or v.type is L.VarType.INTEGER
            var = ' variability="discrete"' if disc else ' variability="continuous"'
        else:
            var = ' variability="continuous"' if v.type is L.VarType.REAL else ' variability="discrete"'
            outputs.append(index)
        lines.append(
            f'    <ScalarVariable name="{escape(v.name)}" valueReference="{vr}" causality="{caus}"{var}'
            f' description="{escape(v.description, {chr(34): "&quot;"})}">'
        )
        attrs = _xml_attr(v, "start", v.start) if v.causality is not L.Causality.OUTPUT else ""
        unit = f' unit="{escape(v.unit)}"' if v.unit and v.type is L.VarType.REAL else ""
        attrs += _xml_attr(v, "min", v.minimum) + _xml_attr(v, "max", v.maximum)
        lines.append(f"      <{v.type.value}{unit}{attrs}/>")
        lines.append("    </ScalarVariable>")
    lines += ["  </ModelVariables>", "  <ModelStructure>", "    <Outputs>"]
    lines += [f'      <Unknown index="{i}"/>' for i in outputs]
    lines += ["    </Outputs>", "    <InitialUnknowns>"]
    lines += [f'      <Unknown index="{i}"/>' for i in outputs]
    lines += ["    </InitialUnknowns>", "  </ModelStructure>", "</fmiModelDescription>", ""]
    return "\n".join(lines)


def _c_double(x: float | None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "NAN"
    return repr(float(x))


def _c_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def layout_header(lay: L.Layout, guid: str, state_magic: str) -> str:
    """The C header ``aq_layout.h``: sizes, offsets, start values, names, bounds."""
    g_real, g_int = L.GLOBAL_REALS, L.GLOBAL_INTS
    n_in = sum(f.causality is L.Causality.INPUT for f in L.BOAT_REAL_FIELDS)
    if any(f.causality is L.Causality.INPUT for f in L.BOAT_REAL_FIELDS[n_in:]):
        raise RuntimeError("per-boat Real inputs must come before the outputs in layout.BOAT_REAL_FIELDS")
    out = [
        "/* Generated by sim_fmu/build.py from sim_fmu/layout.py. Do not edit. */",
        "#ifndef AQ_LAYOUT_H",
        "#define AQ_LAYOUT_H",
        "#include <math.h>",
        "#include <stdint.h>",
        f"#define AQ_GUID {_c_str(guid)}",
        f"#define AQ_STATE_MAGIC {_c_str(state_magic)}",
        f"#define AQ_N_BOATS {lay.n_boats}",
        f"#define AQ_MAX_CIRCLES {L.MAX_CIRCLES}",
        f"#define AQ_MAX_BOXES {L.MAX_BOXES}",
        f"#define AQ_MAX_WAVE_COMPONENTS {L.MAX_WAVE_COMPONENTS}",
        f"#define AQ_N_RAYS {L.N_RAYS}",
        f"#define AQ_N_REAL {lay.n_real}",
        f"#define AQ_N_INT {lay.n_int}",
        f"#define AQ_INT_VR_BASE {lay.int_base}",
        f"#define AQ_N_GLOBAL_REAL {len(g_real)}",
        f"#define AQ_N_GLOBAL_INT {len(g_int)}",
        f"#define AQ_BOAT_REAL_BASE {lay.boat_real_base}",
        f"#define AQ_BOAT_REAL_STRIDE {L.BOAT_REAL_STRIDE}",
        f"#define AQ_BOAT_INT_BASE {len(g_int)}",
        f"#define AQ_BOAT_INT_STRIDE {L.BOAT_INT_STRIDE}",
        f"#define AQ_BOAT_N_INPUT_REAL {n_in}",
    ]
    for i, v in enumerate(g_real):
        if "[" not in v.name:
            out.append(f"#define R_{v.macro} {i}")
    names = [v.name for v in g_real]
    out.append(f"#define R_CIRCLE_BASE {names.index('circle[0].north')}")
    out.append(f"#define R_BOX_BASE {names.index('box[0].north')}")
    for i, v in enumerate(g_int):
        out.append(f"#define I_{v.macro} {i}")
    for i, f in enumerate(L.BOAT_REAL_FIELDS):
        out.append(f"#define B_{f.macro.removeprefix('BOAT_')} {i}")
    for i, f in enumerate(L.BOAT_INT_FIELDS):
        out.append(f"#define BI_{f.macro.removeprefix('BOAT_')} {i}")

    def arr(ctype: str, name: str, items: list[str]) -> str:
        body = ",\n    ".join(items)
        return f"static const {ctype} {name}[] = {{\n    {body}\n}};"

    out.append(arr("double", "aq_global_real_start", [_c_double(v.start) for v in g_real]))
    out.append(arr("double", "aq_global_real_min", [_c_double(v.minimum) for v in g_real]))
    out.append(arr("double", "aq_global_real_max", [_c_double(v.maximum) for v in g_real]))
    out.append(arr("char *const", "aq_global_real_names", [_c_str(v.name) for v in g_real]))
    out.append(arr("int32_t", "aq_global_int_start", [str(int(v.start)) for v in g_int]))
    out.append(arr("int32_t", "aq_global_int_min", [str(int(v.minimum)) for v in g_int]))
    out.append(arr("int32_t", "aq_global_int_max", [str(int(v.maximum)) for v in g_int]))
    out.append(arr("char *const", "aq_global_int_names", [_c_str(v.name) for v in g_int]))
    pad = L.BOAT_REAL_STRIDE - len(L.BOAT_REAL_FIELDS)
    out.append(arr("double", "aq_boat_real_start",
                   [_c_double(f.start or 0.0) for f in L.BOAT_REAL_FIELDS] + ["0.0"] * pad))
    out.append(arr("char *const", "aq_boat_real_names",
                   [_c_str(f.name) for f in L.BOAT_REAL_FIELDS] + ['""'] * pad))
    out.append(arr("int32_t", "aq_boat_int_start", [str(int(f.start or 0)) for f in L.BOAT_INT_FIELDS]))
    out += ["#endif", ""]
    return "\n".join(out)


@dataclass(frozen=True)
class GeneratedSources:
    guid: str
    model_description: str
    files: dict[str, bytes]
    """Files of the FMU's ``sources/`` folder."""


def generate(n_boats: int) -> GeneratedSources:
    """Generates the interface files for ``n_boats`` boats (deterministic)."""
    lay = L.Layout(n_boats)
    files = {name: (CSRC / name).read_bytes() for name in (*MODEL_SOURCES, *MODEL_HEADERS)}
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + files[name])
    digest.update(model_description(lay, "{}").encode())
    guid = "{" + str(uuid.UUID(bytes=digest.digest()[:16], version=4)) + "}"
    magic = digest.hexdigest()[:7]
    files["aq_layout.h"] = layout_header(lay, guid, magic).encode()
    return GeneratedSources(guid, model_description(lay, guid), files)


def compile_binary(src_dir: Path, out_so: Path, cc: str | None = None) -> None:
    """Compiles the model sources in ``src_dir`` into a shared library."""
    cc = cc or os.environ.get("CC", "cc")
    cmd = [cc, *CFLAGS, "-shared", f"-I{src_dir}", f"-I{fmi_headers_dir()}",
           *[str(src_dir / s) for s in MODEL_SOURCES], "-o", str(out_so), "-lm"]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except FileNotFoundError as e:
        raise BuildError(f"C compiler {cc!r} not found; install gcc or set CC to a C99 compiler") from e
    if res.returncode != 0:
        raise BuildError(f"compiling the FMU failed ({' '.join(cmd)}):\n{res.stderr}")


def compile_harness(sources: GeneratedSources, out_exe: Path) -> None:
    """Compiles the C-only stepping harness (bench/harness) against the model sources."""
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp)
        for name, data in sources.files.items():
            (src / name).write_bytes(data)
        cc = os.environ.get("CC", "cc")
        cmd = [cc, *CFLAGS, f"-I{src}", f"-I{fmi_headers_dir()}", *[str(src / s) for s in MODEL_SOURCES],
               str(CSRC / "aq_harness.c"), "-o", str(out_exe), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            raise BuildError(f"compiling the C harness failed ({' '.join(cmd)}):\n{res.stderr}")


def _write_zip(root: Path, fmu_path: Path) -> None:
    with zipfile.ZipFile(fmu_path, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            info = zipfile.ZipInfo(path.relative_to(root).as_posix(), date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, path.read_bytes())


def build_fmu(out_dir: Path, n_boats: int = 1) -> Path:
    """Builds ``AquaDrone.fmu`` for ``n_boats`` boats into ``out_dir``; returns its path."""
    gen = generate(n_boats)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / (f"{MODEL_IDENTIFIER}.fmu" if n_boats == 1 else f"{MODEL_IDENTIFIER}_{n_boats}.fmu")
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".build-") as tmp:
        root = Path(tmp) / "fmu"
        (root / "sources").mkdir(parents=True)
        (root / "binaries" / fmpy.platform).mkdir(parents=True)
        (root / "modelDescription.xml").write_text(gen.model_description, encoding="utf-8")
        for name, data in gen.files.items():
            (root / "sources" / name).write_bytes(data)
        compile_binary(root / "sources", root / "binaries" / fmpy.platform /
                       f"{MODEL_IDENTIFIER}{fmpy.sharedLibraryExtension}")
        staged = Path(tmp) / target.name
        _write_zip(root, staged)
        os.replace(staged, target)
    return target


def cached_fmu(n_boats: int = 1) -> Path:
    """The path of a built FMU for ``n_boats`` boats, building it on first use."""
    gen = generate(n_boats)
    key = hashlib.sha256((gen.guid + "|" + " ".join(CFLAGS) + "|" + fmpy.platform).encode()).hexdigest()[:16]
    entry = cache_root() / "fmu" / key
    name = f"{MODEL_IDENTIFIER}.fmu" if n_boats == 1 else f"{MODEL_IDENTIFIER}_{n_boats}.fmu"
    if (entry / name).is_file():
        return entry / name
    entry.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=entry.parent, prefix=f".{key}-"))
    try:
        built = build_fmu(staging, n_boats)
        entry.mkdir(exist_ok=True)
        os.replace(built, entry / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return entry / name

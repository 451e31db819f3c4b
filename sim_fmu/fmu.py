"""A thin, typed layer over the AquaDrone FMU.

FMPy loads the binary and runs the lifecycle calls (instantiate, setup, initialize,
terminate, free). The per-step calls go through a fast path: the raw ``fmi2SetReal``,
``fmi2DoStep`` and ``fmi2GetReal`` of the loaded library, called with preallocated
NumPy buffers, one set, one step and one get per communication step. Every status
code is checked at that single call point and turned into :class:`FmuError`, which
carries the function name and the FMU's own log messages.

Lifecycle::

    with BatchFmu.open(n_boats=64, parameters={"lidar.maxRange": 12.0}) as fmu:
        fmu.inputs[:, 0] = 0.5          # port motor of every boat
        fmu.step()
        north = fmu.outputs[:, fmu.out_index["north"]]
"""

from __future__ import annotations

import contextlib
import ctypes
import shutil
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE

from aquashield.sim_fmu import build
from aquashield.sim_fmu.layout import BOAT_REAL_OFFSET, GLOBAL_INTS, GLOBAL_REALS, N_RAYS, Layout

FMI2_OK, FMI2_WARNING, FMI2_DISCARD, FMI2_ERROR, FMI2_FATAL = range(5)
_STATUS = {0: "fmi2OK", 1: "fmi2Warning", 2: "fmi2Discard", 3: "fmi2Error", 4: "fmi2Fatal", 5: "fmi2Pending"}

LIDAR_FIELDS = tuple(f"lidar[{i}]" for i in range(N_RAYS))
STATE_FIELDS = ("north", "east", "heading", "surgeSpeed", "swaySpeed", "yawRate", "clearance")
"""Outputs the navigation task reads every step (besides the lidar)."""
SENSOR_FIELDS = ("gpsLatitude", "gpsLongitude", "gpsFixTime", "compassHeading")
ENV_FIELDS = ("leftPropSpeed", "rightPropSpeed", "waveElevation", "seaStateHs", "seaStateDirection",
              "elapsed")
ALL_OUTPUTS = LIDAR_FIELDS + STATE_FIELDS + SENSOR_FIELDS + ENV_FIELDS
INPUT_FIELDS = ("leftPower", "rightPower")
RESET_REAL_FIELDS = ("resetNorth", "resetEast", "resetHeading")

_GLOBAL_NAMES = {v.name for v in GLOBAL_REALS}
_GLOBAL_INT_NAMES = {v.name for v in GLOBAL_INTS}


class FmuError(RuntimeError):
    """An FMI call failed. ``function`` is the FMI function, ``messages`` the FMU's log."""

    def __init__(self, function: str, status: int, messages: Sequence[str]):
        self.function = function
        self.status = status
        self.messages = list(messages)
        detail = "; ".join(self.messages) if self.messages else "the FMU logged no message"
        super().__init__(f"{function} returned {_STATUS.get(status, status)}: {detail}")


@dataclass(frozen=True)
class ResetRequest:
    """Pose and seed a boat takes at the next step."""

    boat: int
    north_m: float
    east_m: float
    heading_rad: float
    seed: int
    circle_mask: int = -1
    """Circles present for the boat from this reset on, bit i = circle i (-1: all)."""
    box_mask: int = -1
    """Boxes present, likewise."""


@dataclass
class FmuSnapshot:
    """A saved simulation state: the FMU's own state plus the wrapper's step count.

    ``data`` is the serialised state (bytes), valid for the same FMU build.
    """

    handle: object | None
    steps: int
    episode: list[int]
    data: bytes


class BatchFmu:
    """One instance of the AquaDrone FMU holding ``n_boats`` boats.

    Use :meth:`open` (a context manager) or call :meth:`close` in ``finally``.
    ``inputs`` is an ``(n_boats, 2)`` float64 buffer of motor commands sent at each
    :meth:`step`; ``outputs`` is an ``(n_boats, len(fields))`` buffer refreshed by it,
    with columns named by ``out_index``.
    """

    def __init__(self, fmu_path: str | Path, parameters: Mapping[str, float | int] | None = None,
                 fields: Sequence[str] = ALL_OUTPUTS, step_size_s: float = 0.1,
                 instance_name: str = "aquadrone"):
        fmu_path = Path(fmu_path)
        if not fmu_path.is_file():
            raise FileNotFoundError(f"FMU {fmu_path} does not exist; build one with `aquashield fmu build`")
        if not step_size_s > 0:
            raise ValueError(f"step_size_s={step_size_s} must be positive, e.g. 0.1 for 10 Hz control")
        self.path = fmu_path
        self.step_size_s = float(step_size_s)
        self._messages: list[str] = []
        self._unzip = Path(tempfile.mkdtemp(prefix="aquadrone-"))
        self._fmu: FMU2Slave | None = None
        self._instantiated = False
        try:
            try:
                extract(str(fmu_path), str(self._unzip))
                md = read_model_description(str(self._unzip))
            except (zipfile.BadZipFile, OSError, ValueError, KeyError) as e:
                raise FmuError("open", FMI2_ERROR, [f"{fmu_path} is not a readable FMU ({e}); rebuild it with "
                                                    "`aquashield fmu build`"]) from None
            if md.coSimulation is None or not any(v.name.endswith(".leftPower") for v in md.modelVariables):
                raise FmuError("open", FMI2_ERROR, [f"{fmu_path} is not an AquaDrone co-simulation FMU"])
            n_boats = sum(1 for v in md.modelVariables if v.name.endswith(".leftPower"))
            self.layout = Layout(n_boats)
            self.n_boats = n_boats
            self._open(md, parameters or {}, tuple(fields), instance_name)
        except BaseException:
            self.close()
            raise

    @classmethod
    def open(cls, n_boats: int = 1, parameters: Mapping[str, float | int] | None = None,
             fields: Sequence[str] = ALL_OUTPUTS, step_size_s: float = 0.1) -> BatchFmu:
        """Opens the cached FMU for ``n_boats`` boats (built on first use)."""
        return cls(build.cached_fmu(n_boats), parameters, fields, step_size_s)

    # ------------------------------------------------------------------ lifecycle
    def _log(self, env, instance_name, status, category, message) -> None:
        text = message.decode("utf-8", "replace").replace("%%", "%") if message else ""
        self._messages.append(text)

    def _check(self, function: str, status: int) -> None:
        if status > FMI2_WARNING:
            messages, self._messages = self._messages, []
            raise FmuError(function, status, messages)

    def _call(self, function: str, fn, *args):
        """Lifecycle call through FMPy, errors turned into FmuError."""
        try:
            fn(*args)
        except FMICallException as e:
            self._check(function, e.status)
        except Exception as e:  # fmpy raises a bare Exception when instantiate returns NULL
            messages, self._messages = self._messages, []
            raise FmuError(function, FMI2_ERROR, messages or [str(e)]) from e
        self._messages.clear()

    def _open(self, md, parameters: Mapping[str, float | int], fields: tuple[str, ...],
              instance_name: str) -> None:
        self._callbacks = fmi2CallbackFunctions()
        self._logger = fmi2CallbackLoggerTYPE(self._log)
        self._callbacks.logger = self._logger
        from fmpy.fmi2 import defaultCallbacks

        self._callbacks.allocateMemory = defaultCallbacks.allocateMemory
        self._callbacks.freeMemory = defaultCallbacks.freeMemory
        self._fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(self._unzip),
                              modelIdentifier=md.coSimulation.modelIdentifier, instanceName=instance_name)
        self._call("fmi2Instantiate", self._fmu.instantiate, False, self._callbacks)
        self._instantiated = True
        self._call("fmi2SetupExperiment", self._fmu.setupExperiment, None, 0.0)
        self._call("fmi2EnterInitializationMode", self._fmu.enterInitializationMode)
        self._set_parameters(parameters)
        self._call("fmi2ExitInitializationMode", self._fmu.exitInitializationMode)
        self._setup_fast_path(fields)

    def _set_parameters(self, parameters: Mapping[str, float | int]) -> None:
        vrs = self.layout.vr_of()
        reals, ints = [], []
        for name, value in parameters.items():
            if name in _GLOBAL_NAMES:
                reals.append((vrs[name], float(value)))
            elif name in _GLOBAL_INT_NAMES:
                if int(value) != value:
                    raise ValueError(f"parameter {name}={value!r} must be an integer")
                ints.append((vrs[name], int(value)))
            else:
                raise ValueError(f"unknown FMU parameter {name!r}; see `aquashield fmu info` for the list")
        if self._fmu is None:
            raise RuntimeError("the FMU is not instantiated")
        if reals:
            self._call("fmi2SetReal", self._fmu.setReal, [v for v, _ in reals], [x for _, x in reals])
        if ints:
            self._call("fmi2SetInteger", self._fmu.setInteger, [v for v, _ in ints], [x for _, x in ints])

    def _setup_fast_path(self, fields: tuple[str, ...]) -> None:
        unknown = [f for f in fields if f not in BOAT_REAL_OFFSET or f in INPUT_FIELDS + RESET_REAL_FIELDS]
        if unknown:
            raise ValueError(f"unknown output field(s) {unknown}; choose from {ALL_OUTPUTS}")
        lay, n = self.layout, self.n_boats
        self.fields = fields
        self.out_index = {f: i for i, f in enumerate(fields)}
        self._in_vr = np.array([[lay.boat_real_vr(k, f) for f in INPUT_FIELDS] for k in range(n)], np.uint32)
        self._out_vr = np.array([[lay.boat_real_vr(k, f) for f in fields] for k in range(n)], np.uint32)
        self.inputs = np.zeros((n, len(INPUT_FIELDS)), np.float64)
        self.outputs = np.zeros((n, len(fields)), np.float64)
        self._episode = [0] * n
        self._reset_vr = [[lay.boat_real_vr(k, f) for f in RESET_REAL_FIELDS] for k in range(n)]
        self._reset_int_vr = [[lay.boat_int_vr(k, f) for f in ("episode", "resetSeed", "circleMask", "boxMask")]
                              for k in range(n)]
        dll = self._fmu.dll
        self._fn_set, self._fn_get, self._fn_step = dll["fmi2SetReal"], dll["fmi2GetReal"], dll["fmi2DoStep"]
        self._fn_set_int = dll["fmi2SetInteger"]
        for f in (self._fn_set, self._fn_get, self._fn_step, self._fn_set_int):
            f.restype = ctypes.c_int
        self._comp = ctypes.c_void_p(self._fmu.component)
        dbl = ctypes.POINTER(ctypes.c_double)
        self._in_vr_p = self._in_vr.ctypes.data_as(ctypes.POINTER(ctypes.c_uint32))
        self._out_vr_p = self._out_vr.ctypes.data_as(ctypes.POINTER(ctypes.c_uint32))
        self._in_p, self._out_p = self.inputs.ctypes.data_as(dbl), self.outputs.ctypes.data_as(dbl)
        self._n_in, self._n_out = ctypes.c_size_t(self._in_vr.size), ctypes.c_size_t(self._out_vr.size)
        self._t, self._h = ctypes.c_double(0.0), ctypes.c_double(self.step_size_s)
        self.steps = 0
        self._refresh()

    def close(self) -> None:
        """Terminates and frees the instance and removes the unpacked FMU. Idempotent."""
        fmu, self._fmu = self._fmu, None
        try:
            if fmu is not None:
                if self._instantiated:
                    # An instance that failed to initialize cannot terminate; it is freed below.
                    with contextlib.suppress(FMICallException):
                        fmu.terminate()
                    fmu.freeInstance()
                fmu.freeLibrary()
        finally:
            self._instantiated = False
            shutil.rmtree(self._unzip, ignore_errors=True)

    def __enter__(self) -> BatchFmu:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------------ fast path
    @property
    def time_s(self) -> float:
        """Communication time, from the integer step count (never accumulated)."""
        return self.steps * self.step_size_s

    def _refresh(self) -> None:
        self._check("fmi2GetReal", self._fn_get(self._comp, self._out_vr_p, self._n_out, self._out_p))

    def step(self) -> None:
        """Sends ``inputs``, advances every boat by one communication step, fills ``outputs``."""
        if self._fmu is None:
            self._require_open()
        self._check("fmi2SetReal", self._fn_set(self._comp, self._in_vr_p, self._n_in, self._in_p))
        self._t.value = self.steps * self.step_size_s
        self._check("fmi2DoStep", self._fn_step(self._comp, self._t, self._h, 1))
        self.steps += 1
        self._check("fmi2GetReal", self._fn_get(self._comp, self._out_vr_p, self._n_out, self._out_p))

    def request_resets(self, requests: Sequence[ResetRequest]) -> None:
        """Makes the listed boats take a new pose and sea at the next :meth:`step`.

        The reset step does not integrate those boats: its outputs describe the new pose.
        """
        if not requests:
            return
        vr_r: list[int] = []
        val_r: list[float] = []
        vr_i: list[int] = []
        val_i: list[int] = []
        for r in requests:
            if not 0 <= r.boat < self.n_boats:
                raise ValueError(f"boat index {r.boat} outside 0..{self.n_boats - 1}")
            vr_r += self._reset_vr[r.boat]
            val_r += (r.north_m, r.east_m, r.heading_rad)
            self._episode[r.boat] += 1
            vr_i += self._reset_int_vr[r.boat]
            val_i += (self._episode[r.boat], r.seed, r.circle_mask, r.box_mask)
        n_r, n_i = len(vr_r), len(vr_i)
        self._check("fmi2SetReal", self._fn_set(self._comp, (ctypes.c_uint32 * n_r)(*vr_r), ctypes.c_size_t(n_r),
                                                (ctypes.c_double * n_r)(*val_r)))
        self._check("fmi2SetInteger", self._fn_set_int(self._comp, (ctypes.c_uint32 * n_i)(*vr_i),
                                                       ctypes.c_size_t(n_i), (ctypes.c_int32 * n_i)(*val_i)))

    # ---------------------------------------------------------------- FMU state
    def save_state(self) -> FmuSnapshot:
        """Captures the whole simulation (every boat, its sea and sensors) for :meth:`restore_state`."""
        fmu = self._require_open()
        try:
            handle = fmu.getFMUstate()
        except FMICallException as e:
            self._check("fmi2GetFMUstate", e.status)
            raise
        return FmuSnapshot(handle, self.steps, list(self._episode), fmu.serializeFMUstate(handle))

    def restore_state(self, snapshot: FmuSnapshot) -> None:
        """Returns the simulation to a snapshot taken from this FMU (or a deserialised one)."""
        fmu = self._require_open()
        try:
            handle = fmu.deSerializeFMUstate(snapshot.data)
            fmu.setFMUstate(handle)
            fmu.freeFMUstate(handle)
        except FMICallException as e:
            self._check("fmi2SetFMUstate", e.status)
            raise
        self.steps = snapshot.steps
        self._episode = list(snapshot.episode)
        self._refresh()

    def free_state(self, snapshot: FmuSnapshot) -> None:
        """Releases a snapshot's FMU-side memory; its serialised bytes stay usable."""
        if snapshot.handle is not None and self._fmu is not None:
            self._fmu.freeFMUstate(snapshot.handle)
        snapshot.handle = None

    def _require_open(self) -> FMU2Slave:
        if self._fmu is None:
            raise RuntimeError("the FMU is closed; open a new BatchFmu")
        return self._fmu

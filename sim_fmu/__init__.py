"""AquaDrone: the boat-and-wave FMU, its Python wrapper and the Gymnasium environments.

- :mod:`aquashield.sim_fmu.build`: generates, compiles and caches the FMI 2.0 Co-Simulation FMU.
- :mod:`aquashield.sim_fmu.fmu`: :class:`BatchFmu`, the typed wrapper with the per-step fast path.
- :mod:`aquashield.core.contract`: the observation and action contracts.
- :mod:`aquashield.sim_fmu.env`, :mod:`aquashield.sim_fmu.vector_env`: ``AquaticNavEnv`` and its vector twin.
- :mod:`aquashield.sim_fmu.scenario`: scenarios as validated TOML data.
"""


import importlib

_EXPORTS = {"Action": "contract", "ActionMode": "contract", "BatchFmu": "fmu", "FmuError": "fmu",
            "Scenario": "scenario", "ScenarioError": "scenario", "load_scenario": "scenario"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    # Lazy, so that the onboard runtime importing aquashield.core.contract does not load FMPy.
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"sim_fmu.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'sim_fmu' has no attribute {name!r}")

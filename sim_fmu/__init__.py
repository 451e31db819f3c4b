"""AquaDrone: the boat-and-wave FMU, its Python wrapper and the Gymnasium environments.

- :mod:`sim_fmu.build`: generates, compiles and caches the FMI 2.0 Co-Simulation FMU.
- :mod:`sim_fmu.fmu`: :class:`BatchFmu`, the typed wrapper with the per-step fast path.
- :mod:`sim_fmu.contract`: the observation and action contracts.
- :mod:`sim_fmu.env`, :mod:`sim_fmu.vector_env`: ``AquaticNavEnv`` and its vector twin.
- :mod:`sim_fmu.scenario`: scenarios as validated TOML data.
"""

from sim_fmu.contract import Action, ActionMode
from sim_fmu.fmu import BatchFmu, FmuError
from sim_fmu.scenario import Scenario, ScenarioError, load_scenario

__all__ = ["Action", "ActionMode", "BatchFmu", "FmuError", "Scenario", "ScenarioError", "load_scenario"]

"""AquaDrone: the boat-and-wave FMU, its Python wrapper, the Gymnasium environments and the SITL.

- :mod:`aquashield.sim_fmu.build`: generates, compiles and caches the FMI 2.0 Co-Simulation FMU.
- :mod:`aquashield.sim_fmu.fmu`: ``BatchFmu``, the typed wrapper with the per-step fast path.
- :mod:`aquashield.sim_fmu.nav`: the navigation task on N boats; :mod:`aquashield.sim_fmu.env` and
  :mod:`aquashield.sim_fmu.vector_env`: ``AquaticNavEnv`` and its vector twin.
- :mod:`aquashield.sim_fmu.scenario`: scenarios as validated TOML data.
- :mod:`aquashield.sim_fmu.evaluate`: a policy's success rate, shielded and unshielded, pair by pair.
- :mod:`aquashield.sim_fmu.sitl`: the FMU boat as a MAVLink vehicle.

The observation and action contract lives in :mod:`aquashield.core.contract`.
"""

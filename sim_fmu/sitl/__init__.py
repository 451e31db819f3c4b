"""Software in the loop: the FMU boat behind a MAVLink 2 endpoint (``aquashield sitl``).

:mod:`~aquashield.sim_fmu.sitl.server` runs the vehicle loop and the MAVLink protocols,
:mod:`~aquashield.sim_fmu.sitl.vehicle` the boat and its autopilot state, :mod:`~aquashield.sim_fmu.sitl.link`
the connection, parsing, faults and ``.tlog``, :mod:`~aquashield.sim_fmu.sitl.params` the
parameter set, and :mod:`~aquashield.sim_fmu.sitl.json_backend` ArduPilot's JSON physics protocol.
"""

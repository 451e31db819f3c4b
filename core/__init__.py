"""The floor every AquaShield package stands on; it imports none of them.

- :mod:`aquashield.core.contract`: the observation, the actions, the motor table and the leg brake.
- :mod:`aquashield.core.geodesy`: flat-earth NED <-> WGS-84.
- :mod:`aquashield.core.mavlink`: the MAVLink vocabulary of the SITL and the daemon.
- :mod:`aquashield.core.index`: the shield index file (reader and writer).
- :mod:`aquashield.core.files`: atomic file writes.
- :mod:`aquashield.core.backend`: where independent tasks run (local processes or Ray).
"""

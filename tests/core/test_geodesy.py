"""The flat-earth conversion matches the FMU's GPS model and inverts itself."""

from __future__ import annotations

import math

import numpy as np

from aquashield.core.geodesy import geodetic_to_ned, ned_to_geodetic
from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest


def test_round_trip():
    for n, e in ((0.0, 0.0), (120.5, -37.25), (-900.0, 800.0)):
        lat, lon = ned_to_geodetic(n, e, 45.4384, 10.6974)
        assert np.allclose(geodetic_to_ned(lat, lon, 45.4384, 10.6974), (n, e), atol=1e-6)


def test_matches_the_fmu_gps_without_noise():
    params = {"gps.noiseStd": 0.0, "gps.rate": 10.0, "waves.Hs": 0.0, "waves.HsMin": 0.0, "waves.HsMax": 0.0}
    with BatchFmu.open(1, params) as fmu:
        fmu.request_resets([ResetRequest(0, 7.0, -4.0, math.radians(30), 1)])
        fmu.step()
        fmu.inputs[:] = 1.0
        for _ in range(20):
            fmu.step()
        o = fmu.out_index
        lat, lon = fmu.outputs[0, o["gpsLatitude"]], fmu.outputs[0, o["gpsLongitude"]]
        n, e = geodetic_to_ned(lat, lon, 45.4384, 10.6974)
        assert math.hypot(n - fmu.outputs[0, o["north"]], e - fmu.outputs[0, o["east"]]) < 1e-6

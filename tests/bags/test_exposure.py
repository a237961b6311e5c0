"""A camera driver's exposure report (parkingtwin/bags/exposure.py): what a RealSense Metadata message says."""

from __future__ import annotations

import numpy as np
import pytest

from parkingtwin.bags.exposure import exposure_of, exposures_at


def test_exposure_times_gain_and_what_is_refused():
    assert exposure_of('{"actual_exposure": 100, "gain_level": 16}') == 1600.0
    assert exposure_of('{"actual_exposure": 250.5}') == 250.5  # no gain: 1
    assert exposure_of('{"actual_exposure": 100, "gain_level": -3}') == 100.0  # a gain that means nothing: 1
    for bad in ('{"actual_exposure": NaN}', '{"actual_exposure": 0}', '{"actual_exposure": true}', '{"gain": 2}',
                '[100]', '{"actual_exposure": "100"}', "not json", '{"actual_exposure": -5}'):
        with pytest.raises(ValueError):
            exposure_of(bad)


def test_each_frame_takes_its_nearest_report_within_the_tolerance():
    reports = [(1_000, 100.0), (2_000, 200.0), (3_000, 400.0)]
    ev = exposures_at(np.array([1_000, 2_010, 3_500, 2_990]), reports, tolerance_ns=50)
    np.testing.assert_allclose(ev[[0, 1, 3]], [0.0, 1.0, 2.0])
    assert np.isnan(ev[2])  # no report within 50 ns
    assert np.isnan(exposures_at(np.array([5]), [], 10)).all()

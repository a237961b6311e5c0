"""Vehicle residue counted on floor texels: footprints from the sim's scene, texels judged by their weights."""

import numpy as np
import shapely

from parkingtwin.eval.residue import texel_residue, vehicle_footprints


def test_footprints_are_inset_and_skip_driving_cars():
    scene = {"vehicles": [{"kind": "parked", "start": [10.0, 5.0, 0.0], "length": 4.4, "width": 1.8},
                          {"kind": "leaving", "start": [20.0, 5.0, np.pi / 2], "length": 4.4, "width": 1.8},
                          {"kind": "driving", "start": [30.0, 5.0, 0.0], "length": 4.4, "width": 1.8}]}
    feet = vehicle_footprints(scene)
    assert len(feet.geoms) == 2
    assert abs(feet.geoms[0].area - 4.0 * 1.4) < 1e-9  # 0.2 m inside the body on every side
    assert shapely.contains_xy(feet, 20.0, 6.9) and not shapely.contains_xy(feet, 21.0, 5.0)  # turned 90 deg
    assert vehicle_footprints({"vehicles": scene["vehicles"][2:]}) is None


def test_texel_residue_counts_texels_mostly_from_vehicles():
    weight = np.array([1.0, 1.0, 1.0, 0.0, 1.0])
    vehicle = np.array([0.9, 0.2, 0.0, 0.0, 0.9])
    inside = np.array([True, True, True, True, False])
    # texel 0 is residue; 1 and 2 are floor; 3 was never seen; 4 is outside every footprint
    assert texel_residue(weight, vehicle, inside) == (1, 3)

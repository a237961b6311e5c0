"""ParkingTwin: training-free streaming 3D reconstruction of parking-lot digital twins."""

import os

# Open3D's and torch's OpenMP pools take turns on every frame; a pool that spin-waits after its turn steals the cores
# from the next one (fusion at 640 x 360 on 2 cores: 129 ms per frame with ACTIVE, 106 ms by default, 79 ms with
# PASSIVE). It must be set before either library starts its pool; an explicit setting in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
__all__ = ["__version__"]

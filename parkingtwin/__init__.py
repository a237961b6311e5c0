"""ParkingTwin: training-free streaming 3D reconstruction of parking-lot digital twins."""

import os

# Open3D's and torch's OpenMP pools take turns on every frame; a pool that spin-waits after its turn steals the cores
# from the next one (fusion at 640 x 360 on 2 cores: 129 ms per frame with ACTIVE, 106 ms by default, 79 ms with
# PASSIVE). It must be set before either library starts its pool; an explicit setting in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# numpy's OpenBLAS starts a thread per core for any matmul past a small size, and its threads spin after each one:
# the sim's renderer spent 307 ms of CPU for 197 ms of wall a frame with them, 210 ms for 210 ms without
# (benchmarks/RESULTS.md); our matmuls are (M, 3) @ (3, 3), where threads buy nothing. The cores go to the processes
# and to the libraries that use them (Open3D, torch, OpenCV).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"
__all__ = ["__version__"]

"""ParkingTwin: training-free streaming 3D reconstruction of parking-lot digital twins."""

__version__ = "0.1.0"
__all__ = ["__version__"]

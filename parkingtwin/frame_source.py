"""What a recorded input gives the twin: the :class:`FrameSource` protocol every reader implements (the ICPARK folder
reader and the TUM reader in ``parkingtwin/datasets.py``, the ROS recording reader in ``parkingtwin/bags/dataset.py``,
and so the sim's output, which is an ICPARK folder). Consumers (``tiles/reconstruct.py``, ``service/robot.py``,
``tiles/mapless.py``, the benchmarks) use only these members. A new recorded input is a class with them, in its own
module, and a branch in ``parkingtwin.datasets.open_dataset``: two files. ``tests/test_frame_source.py`` runs one
contract over every reader.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .camera import Intrinsics
from .datasets import Frame
from .photometric import Photometric

__all__ = ["FrameSource"]


@runtime_checkable
class FrameSource(Protocol):
    """A sequence of RGB-D frames with their poses in the map's world.

    ``K``: the camera. ``names``: frame ``i``'s name (a file stem, or a recording's stamp in ns), unique, the key of
    its exposure in ``photometric`` and of its ground truth where there is one. ``depth_scale``: units per metre of
    :meth:`raw_depth`. ``photometric``: the exposure per frame and the vignette the recording itself gives (None:
    none; the twin estimates them, ``parkingtwin/selfcal.py``). ``sequence_id``: a stable name of the sequence, the
    key its frames are logged under in the store.
    """

    K: Intrinsics
    names: list[str]
    depth_scale: float
    photometric: Photometric | None

    def __len__(self) -> int: ...

    @property
    def sequence_id(self) -> str: ...

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) float64 camera-to-world of frame ``i``, metres."""
        ...

    def colour(self, i: int, corrected: bool = True) -> np.ndarray:
        """(H, W, 3) uint8 sRGB of frame ``i``; ``corrected``: at the reference exposure where ``photometric``
        gives the frame's."""
        ...

    def raw_depth(self, i: int) -> np.ndarray:
        """(H, W) depth of frame ``i`` as recorded, ``depth_scale`` units per metre, 0 invalid."""
        ...

    def frame(self, i: int, bin: int = 1) -> Frame:
        """Frame ``i``: colour (corrected), depth in metres (float32, 0 invalid) and pose; with ``bin`` b > 1 binned
        b x b, with its camera in ``Frame.K``."""
        ...

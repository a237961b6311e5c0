"""ROS recordings (rosbag2 MCAP/sqlite3, ROS 1 .bag) read as frame sequences, and written from one.

The names load on first use: the CLI declares the recording flags (``flags.py``) without importing the readers."""

from __future__ import annotations

import importlib

__all__ = ["BagDataset", "BagOptions", "Camera", "bag_paths", "is_bag"]

_WHERE = {"BagDataset": "dataset", "BagOptions": "dataset", "bag_paths": "dataset", "is_bag": "dataset",
          "Camera": "topics"}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""ROS recordings (rosbag2 MCAP/sqlite3, ROS 1 .bag) read as frame sequences, and written from one."""

from .dataset import BagDataset, BagOptions, bag_paths, is_bag
from .topics import Camera

__all__ = ["BagDataset", "BagOptions", "Camera", "bag_paths", "is_bag"]

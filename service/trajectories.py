"""Where each robot has been: the worker keeps a bounded trail of poses per robot, for a dashboard opened late.

A pose is kept when the robot has moved ``step_m`` since the last one kept (a robot standing still adds nothing),
at most ``points`` per robot (the oldest go first) and ``max_robots`` robots (the one heard from longest ago goes).
The poses are those of the frames fused, in world metres, the camera's optical axis on the floor as the heading.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque

__all__ = ["TRAJECTORIES_SCHEMA", "Trajectories"]

TRAJECTORIES_SCHEMA = "parkingtwin.trajectories/1"


class Trajectories:
    """Thread-safe: :meth:`add` from the fuse thread, :meth:`message` from zenoh's."""

    def __init__(self, points: int = 2000, step_m: float = 0.2, max_robots: int = 64) -> None:
        if points < 1 or step_m < 0 or max_robots < 1:
            raise ValueError(f"trajectory bounds must be positive: points {points}, step {step_m} m, "
                             f"robots {max_robots}")
        self.points, self.step_m, self.max_robots = points, step_m, max_robots
        self.trails: OrderedDict[str, deque[tuple[int, float, float, float]]] = OrderedDict()
        self.lock = threading.Lock()

    def add(self, robot: str, stamp_ns: int, x: float, y: float, yaw_deg: float) -> bool:
        """The robot's pose at ``stamp_ns``; returns whether it was kept (moved far enough from the last kept)."""
        with self.lock:
            trail = self.trails.get(robot)
            if trail is None:
                if len(self.trails) >= self.max_robots:
                    self.trails.popitem(last=False)
                trail = self.trails[robot] = deque(maxlen=self.points)
            self.trails.move_to_end(robot)
            if trail and math.hypot(x - trail[-1][1], y - trail[-1][2]) < self.step_m:
                return False
            trail.append((int(stamp_ns), round(float(x), 3), round(float(y), 3), round(float(yaw_deg), 1)))
            return True

    def message(self, site: str, floor: str, worker: str) -> dict:
        """The ``parkingtwin.trajectories/1`` message: per robot its kept poses, oldest first, as columns."""
        with self.lock:
            robots = {r: {"stamp_ns": [p[0] for p in t], "x": [p[1] for p in t], "y": [p[2] for p in t],
                          "yaw_deg": [p[3] for p in t]} for r, t in self.trails.items()}
        return {"schema": TRAJECTORIES_SCHEMA, "site": site, "floor": floor, "worker": worker, "robots": robots,
                "step_m": self.step_m, "points": self.points, "stamp_ns": time.time_ns()}

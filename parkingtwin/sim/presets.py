"""Benchmark presets: tiny (tests), demo, region (about 4,300 frames, like one of the paper's regions), full."""

from __future__ import annotations

from dataclasses import dataclass, field

from .lot import LotSpec

__all__ = ["SimPreset", "PRESETS"]


@dataclass(frozen=True)
class SimPreset:
    name: str
    lot: LotSpec = field(
        default_factory=LotSpec
    )  # used when no map is given (and, for region/full, when ICPARK is absent)
    use_icpark: bool = False  # region and full default to the paper's own ICPARK map
    frames: int | None = None  # None: the whole route
    width: int = 1280
    height: int = 720
    occupancy: float = 0.5  # share of the spaces near the route with a parked car
    moving_share: float = 0.15  # of those, leaving or arriving during the sequence
    map_error_m: float = 0.02  # what the map does not know: structure shifted by up to this
    curbs: bool = True  # curbs and pipes below 0.5 m along some walls
    highlights: bool = True
    trajectory: str | None = None  # a TUM file of camera poses to follow instead of the lanes (sim --trajectory)
    pose_noise: str = "none"  # the written poses' odometry (parkingtwin.sim.odometry.Drift); the true in gt/pose
    eval_every: int = 30  # a held-out pose (0.5 m aside, 10 deg of yaw) every this many frames
    fps: float = 30.0
    speed_kmh: float = 5.0
    camera_height_m: float = 1.5


PRESETS = {
    "tiny": SimPreset("tiny", LotSpec(aisles=1, spaces_per_row=6), frames=40, width=320, height=180, occupancy=0.5,
                      eval_every=10),
    "demo": SimPreset("demo", LotSpec(aisles=2, spaces_per_row=12), frames=600, occupancy=0.7),
    "region": SimPreset("region", LotSpec(aisles=6, spaces_per_row=30), use_icpark=True, frames=4300, occupancy=0.5),
    "full": SimPreset("full", LotSpec(aisles=16, spaces_per_row=44), use_icpark=True, frames=None, occupancy=0.45),
}

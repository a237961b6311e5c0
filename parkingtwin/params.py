"""Run parameters: frozen dataclasses whose defaults are the paper's values, loaded from one TOML file.

A TOML file holds one table per section (``[map]``, ``[geometry]``, ``[tiles]``); keys it leaves out keep
their defaults. CLI flags are applied on top with :func:`with_overrides`. Every run stores
:func:`to_dict` of the parameters it used.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from .checks import check_params, coerce
from .errors import InputError

__all__ = [
    "ColourMode",
    "MapParams",
    "GeometryParams",
    "TileParams",
    "DynamicParams",
    "FusionParams",
    "WeightParams",
    "SeamParams",
    "DatasetParams",
    "ExposureParams",
    "RegistrationParams",
    "ServiceParams",
    "OccupancyParams",
    "Params",
    "load_params",
    "to_dict",
    "to_toml",
    "with_overrides",
]


@dataclass(frozen=True)
class MapParams:
    """How a map file becomes a metric floor plan."""

    profile: str = "auto"  # auto | osm | icpark | lanelet2 | autoware | FILE.toml (parkingtwin/osm/schemes/)
    level: str | None = None  # None: the lowest level of a multi-level map
    units: str = "auto"  # auto (local_x/local_y where every node has them, else the profile's) | local | geodetic | map
    slot_width_m: float = 2.5  # median short side of the parking spaces, scales map units
    metres_per_unit: float | None = None  # explicit scale for map units; overrides slot_width_m
    wall_thickness_m: float = 0.20  # line walls are buffered to this thickness
    outer_wall_thickness_m: float = 0.30  # solid band outside the floor boundary
    max_extent_m: float = 3000.0  # a floor wider than this is a stray node or the wrong units, not a car park
    # crop a site or town map to its car park: a box in the map's coordinates (lon/lat degrees for a geodetic map:
    # west, south, east, north), or the parking area with the most spaces and this margin in metres around it
    bbox: tuple[float, float, float, float] | None = None
    around_parking_m: float | None = None
    lane_reach_m: float = 6.0  # without a floor or boundary, lanes count this far beyond the structure (an aisle)


@dataclass(frozen=True)
class GeometryParams:
    """M_geo: the map's TSDF and its zero-level mesh (paper: voxel 0.10 m, H 3.0 m, tau 0.40 m)."""

    voxel_m: float = 0.10
    storey_height_m: float = 3.0
    tau_m: float = 0.40
    slab_m: float = 0.20  # floor slab under the mesh, so that the assembled floor is a closed solid
    simplify_m: float = 0.05  # Douglas-Peucker tolerance on the zero-level contours (half a voxel)
    floor_texel_m: float = 0.02  # surface-sample spacing on the floor: resolves 12-15 cm parking lines
    wall_texel_m: float = 0.02  # surface-sample spacing on walls and columns
    ceiling: bool = True  # the level set's top over free space (an indoor deck); false for an open-air roof deck
    ceiling_texel_m: float = 0.08  # seen from further than the floor, no markings (benchmarks/RESULTS.md)


@dataclass(frozen=True)
class TileParams:
    """The OSM-aligned square tile grid: tile (i, j) covers [i S, (i+1) S) x [j S, (j+1) S)."""

    size_m: float = 16.0


@dataclass(frozen=True)
class DynamicParams:
    """M_dyn: the four constraint fields (the paper's thresholds) and the fusion rule (see parkingtwin/dynamic.py)."""

    normal_deg: float = 20.0
    height_m: tuple[float, float] = (0.5, 2.5)
    edge_m_per_px: float = 1.0
    inconsistency_m: float = 0.3
    silhouette_px: int = 12  # ours, at 1280 x 720: inconsistent only in front of the model within this many columns
    between_px: int = 6  # ours, at 1280 x 720: ... or between two within them, in a run this wide (a car by a column)
    glass_px: int = 4  # ours, at 1280 x 720: a depth hole this near a point the mask grows over is the car's (glass)
    hole_enclosed: float = 0.5  # ours: a depth hole whose rim is this share vehicle mask is the vehicle's (> 1: never)
    hole_neck_px: int = 8  # ours, at 1280 x 720: ... judged apart from the holes it touches through a neck this narrow
    contact_m: float = 0.03  # ours: below the mask, a point this high above the floor is the car's foot, not the floor
    dilate_px: int = (
        5  # the authors' dilation at 1280 x 720 (rule paper_dilate); fusion keeps this guard round any mask
    )
    rule: str = "core"
    min_blob_px: int = 160  # at 1280 x 720; scaled with the image area
    grow_floor_m: float = 0.1  # growth reaches down to this height (wheels, bumpers)
    mask_width_px: int = 320  # the core rule runs on the fields decimated to about this width (parkingtwin/dynamic.py)
    static_depth_stride: int = 4  # D_M casts one ray in 4 x 4 pixels and the patch changes (geometry/raycast.py)


class ColourMode(StrEnum):
    """The paper's three colour configurations: how a texel's fused sums become its colour."""

    A = "A"  # sRGB average
    B = "B"  # LAB average
    C = "C"  # LAB with power-flattened luminance, seams smoothed at the bake (the paper's)

    @classmethod
    def of(cls, value: str) -> ColourMode:
        """``value`` as a mode; ValueError naming the three for anything else."""
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"unknown fusion mode {value!r} (A, B or C)") from None


@dataclass(frozen=True)
class FusionParams:
    """Fusion parameters (the paper's values) and which pixels may give colour."""

    gamma_L: float = 0.5  # luminance weights are w ** gamma_L
    agree_m: float = 0.3  # a pixel gives colour only where its depth is this close to the model's
    hole_window_px: int = 21  # at 1280 x 720: a depth hole gives colour where its neighbours' mean depth agrees
    hole_support: float = 0.5  # ours: ... and at least this share of its window has depth (0: one neighbour does)
    max_width_px: int = 640  # wider frames are binned by an integer factor to at most this width (0: never)
    ceiling_stride: int = 2  # ceiling pixels fused: one in 2 x 2 (its texels are 4x the floor's; benchmarks/RESULTS.md)
    colour_mode: ColourMode = ColourMode.C  # how the sums become colours at the bake (the paper's A, B, C)


@dataclass(frozen=True)
class WeightParams:
    """The paper's four weights."""

    angle_full_deg: float = 30.0  # Hann window on the incidence angle: 1 below,
    angle_zero_deg: float = 75.0  # 0 above
    ceiling_angle_zero_deg: float = 85.0  # the ceiling's window (ours; see tiles/fuser.py)
    # the fallback tier (ours, issue 17): floor and wall views between angle_zero_deg and this, weighted by the window
    # widened to it, kept apart and shown only where the observed tier is empty (at or below angle_zero_deg: none)
    fallback_angle_zero_deg: float = 85.0
    fallback_guard_px: int = 15  # ... only this far (at 1280 wide) from the vehicle mask: grazing views of car edges
    distance_m: float = 5.0  # Lorentzian distance decay 1 / (1 + (d / 5 m)^2)
    quality_power: float = 1.5  # image quality q ** 1.5
    gradient_m_per_px: float = 0.5  # depth-gradient weight 1 below, exp(-2 (g - 0.5)^2) above
    sharp_scale: float = (
        0.005  # Laplacian variance at which sharpness is 1 - 1/e (measured: sharp 0.012-0.02, blurred 0.002)
    )


@dataclass(frozen=True)
class SeamParams:
    variance_threshold: float = 100.0  # RGB 0..255 units squared
    sigma_s_m: float = 0.10
    sigma_c: float = 15.0  # RGB 0..255 units
    radius_sigmas: float = 2.0  # the filter window reaches this many sigma_s
    chunk: int = 4096  # seam samples filtered at once (bounds memory; 4096 is the fastest on 2 cores)


@dataclass(frozen=True)
class DatasetParams:
    """How a dataset's poses are read: options for a wheeled robot's odometry, off by default."""

    camera_height_m: float | None = None  # put every camera at this height above the floor
    level_camera: bool = False  # remove roll and pitch (keep the heading)
    photometric: bool = True  # undo the camera's exposure and vignetting where the sequence has them (photometric.py)


@dataclass(frozen=True)
class ExposureParams:
    """Photometric self-calibration of frames that come without their exposure (parkingtwin/selfcal.py; ours)."""

    # estimate each frame's exposure against the twin where the recording does not give it (a real robot's
    # recording never does); false: fuse such frames as they are
    estimate: bool = True
    per_channel: bool = False  # a gain per linear channel (a camera with auto white balance); false: one gain
    vignette: bool = True  # estimate the lens' vignetting too (where the recording gives no vignette.png)
    # the twin's reference exposure: the one at which a camera's first frame (sharing nothing with the twin) has this
    # mean linear luminance (a normally exposed photograph's mid-grey)
    reference_grey: float = 0.18
    # the estimate reads walls and ceiling only where they share enough with the twin: a floor's highlights move
    # with the camera (demo, floor only: 0.29 stops of drift over 600 frames; walls 0.07, ceiling 0.08)
    matte_only: bool = True
    min_shared: int = 500  # observations shared with the twin that an estimate needs; fewer: the last one is kept
    min_twin_weight: float = 0.3  # ... each on a sample with at least this much fused weight
    max_samples: int = 8000  # observations an estimate reads at the most (an even subsample: 0.0015 stops of noise)
    vignette_frames: int = 300  # the vignetting fit's memory, in frames
    vignette_pair_frames: int = 10  # each frame is paired with a keyframe taken at most this many frames before
    vignette_min_cell: float = 500.0  # pairs each ninth of the image needs before the fit is used
    # an offline run pairs this many frames for the vignetting before it fuses the first (a live worker cannot: its
    # camera's first frames are fused before its vignetting is known; on the demo the fit held after 10 frames)
    prime_frames: int = 30


@dataclass(frozen=True)
class RegistrationParams:
    """Each frame's pose registered to the map's static model before it is fused (parkingtwin/registration.py; ours:
    the paper fuses at the poses given)."""

    # register every frame: a robot's odometry drifts about 1 % of the distance driven; a correction that the depth
    # does not constrain keeps the odometry's (so exact poses stay as they are)
    enabled: bool = True
    # one frame in this many is registered; between them the odometry, corrected as the last registered frame was
    # (30 frames a second drift millimetres apart; the track's covariance grows with the distance, not the frames)
    every_frames: int = 1
    width_px: int = 120  # the depth is sampled to about this many columns (the fit needs planes, not detail)
    # the gates close over this many iterations; after them the fit goes on while an iteration moves the pose more
    # than converged_m (a radian counting lever_m), up to max_iterations. The model is cast again (pairs from the
    # pose reached) once the pose has moved recast_m since the last cast: a frame's drift is millimetres, so most
    # frames are cast 1.3 times (demo seeds 47, 59 and 67: within 0.03 dB and 0.2 cm of ATE of two casts and five
    # iterations, in a third of the time), a robot's first frame as often as it needs
    iterations: int = 3
    max_iterations: int = 10
    converged_m: float = 0.01
    recast_m: float = 0.02
    gate_m: float = 0.5  # pairs farther from their plane are dropped: in the first iteration ...
    final_gate_m: float = 0.1  # ... closing to this in the last (a parked car's body is 0.2 m and more above the floor)
    max_depth_m: float = 12.0  # depth beyond this is too noisy to register with (a stereo camera's error grows as z^2)
    noise_depth_m: float = 5.0  # a pair's weight falls as 1 / (1 + (z / this)^2)^2 (the depth's variance)
    lever_m: float = 5.0  # a radian of rotation counts as this many metres in the fit's conditioning
    min_pixels: int = 300  # pairs within the gate a correction needs
    min_information: float = 0.01  # a direction is constrained when its normalised information reaches this
    max_step_m: float = 0.5  # a correction farther from the guess is refused (not a frame's drift: a wrong fit)
    max_step_deg: float = 5.0
    # the floor's painted lines paired with the map's space outlines weigh this share of the fit (0: not used): an
    # aisle's floor and far walls leave the position along it unconstrained
    marking_share: float = 0.3
    markings_fill_only: bool = True  # ... and count only in the directions the structure leaves unconstrained
    marking_px: int = 15  # the top-hat's width: paint is a thinner bright line than this many pixels
    marking_contrast: float = 0.25  # ... brighter than its surroundings by this share of their level
    marking_depth_m: float = 10.0  # markings farther than this are too thin to find
    max_marking_pixels: int = 1500  # the markings' pixels are subsampled evenly to at most this many
    # a frame's markings count when at least this share of its pixels pair with an outline (the demo lot at 640 x 360:
    # 1,500 a frame, 0.7 %; a turn's motion blur leaves a few glints, which once pulled a pose 19 cm off)
    min_marking_share: float = 0.002
    # the filter that carries the correction from frame to frame (registration.PoseTrack): how fast the odometry
    # drifts (per square-root metre driven) and how well a fully constrained fit knows the pose (the map's accuracy)
    odometry_sigma_m: float = 0.02
    odometry_sigma_deg: float = 0.1
    map_sigma_m: float = 0.03
    # the drift's rate (the correction's change per metre driven: an odometry's scale and heading bias) tracked as
    # well: how fast it may change, per square-root metre (0: the drift is a random walk only, which lags behind a
    # bias: held-out seed 67, 33.11 against 34.10 dB, wheel odometry 32.04 against 33.95), and how well it is
    # known at the start (metres per metre)
    drift_rate_sigma: float = 0.01
    initial_drift_rate: float = 0.01
    initial_sigma_m: float = 0.3  # how well a robot's first pose is known
    initial_sigma_deg: float = 2.0
    innovation_gate: float = 0.999  # a fit farther from the track than this chi-square quantile is refused ...
    lost_after: int = 10  # ... and after this many in a row the track starts afresh


@dataclass(frozen=True)
class ServiceParams:
    """The live worker: its queue, its cadence, and what a frame message may be (parkingtwin.service)."""

    queue: int = 64  # frames of one robot waiting to be fused; a frame that finds its robot's full is dropped, counted
    queue_mb: float = 512.0  # payloads waiting, all robots; shared fairly (service/inbox.py): at most twice this
    max_robots: int = 64  # robots with frames waiting at once
    # a frame that would wait longer than this to be fused (its robot's frames before it, the robots served in turn,
    # at the fuse thread's pace now), or has waited that long when the fuse thread comes to it, is refused, counted
    # as queue_late (its robot sends it again later); 0: no bound in time. With bake_lag_s it bounds a frame's
    # latency on a machine that cannot keep up: frames are refused and counted, not shown a minute late
    queue_s: float = 2.0
    # > 0: the fuse thread takes no frame while one fused has waited this long to be shown (the bake behind): frames
    # wait in the queue meanwhile, where queue_s bounds them. Off by default: at 2 s two robots beside two CPU-bound
    # processes waited 6.2-7.0 s at p95 against 10.4 s without it, but fused 237-283 of 600 frames against 574
    # (benchmarks/RESULTS.md)
    bake_lag_s: float = 0.0
    # the coalescing window: dirty tiles are checkpointed, baked and published at most this often (once the bake
    # can take them); 3 s rounds gave a frame-to-update latency of p50 5.3 s, p95 9.1 s (demo 640 x 360, 10 frames/s)
    bake_every_s: float = 0.25
    # how often the tiles changed since are committed to the store (the bake shows them from memory meanwhile): a
    # dense demo tile's state takes 200-300 ms to write, and committing at every bake put the commit in every frame's
    # latency (p50 0.43 s of 1.98 s, demo 640 x 360, 10 frames/s); a worker killed loses at most this much fusion
    commit_every_s: float = 5.0
    # a worker no frame reached for this long commits what it fused at once, not at the next commit_every_s: robots
    # keep their frames until a commit holds them (service/acks.py), and a quiet worker's commit costs no frame's
    # latency
    commit_idle_s: float = 1.0
    # the most of the time the bake thread takes: after a round of d s the next waits d (1 - share) / share, so that
    # under overload bakes are shed before frames are (ICPARK region, 4 robots at 2.5 frames/s: bakes took 97 %)
    bake_share: float = 0.3
    # the live tile updates' texture codec: jpeg encodes a 800 x 800 floor texture in 2-3 ms against PNG's 13-28 ms,
    # at 42-52 dB PSNR to it, 13-34 KB against 4-146 KB (demo 640 x 360; benchmarks/RESULTS.md); png is lossless
    texture: str = "jpeg"
    # the live bake infers never-seen texels from the seen ones (parkingtwin/inpaint.py); false: the map's drawing
    # there. The inference is most of a bake's time: a round publishes what the frames saw and the bake thread infers
    # the rest when it is idle (service/baker.py), each tile at most every ``infer_every_s`` (meanwhile its unseen
    # texels keep the last inferred colours)
    infer_unseen: bool = True
    infer_every_s: float = 2.0
    # ... and only while no frame waits for a round (the frames' bakes first), unless a tile has waited this long
    infer_starve_s: float = 10.0
    # a tile whose bake only a neighbour's frames changed (the seams across their border) is baked after the tiles
    # frames wait for, at most this much later: a demo round baked 4.8 tiles of which 2-3 held frames
    neighbour_wait_s: float = 1.0
    status_every_s: float = 1.0
    # tile states kept on the device: the fleet's working set, not one camera's (ICPARK region, 4 robots at 2.5
    # frames/s: 512 MB fused 1,833 of 4,300 frames at 216 ms each, evicting and reloading; 2048 MB all at 43 ms)
    cache_mb: float = 2048.0
    # the last bakes kept for incremental ones (a tile's bake is its textures and texel states: about 5 MB on ICPARK):
    # the fleet's tiles, not one robot's; a tile whose last bake is not kept is baked whole (ICPARK: 1.1-1.7 s against
    # 0.5 s for a whole tile's change; four robots over the whole floor bake 60 tiles a round)
    bakes_kept_mb: float = 512.0
    max_pixels: int = 1920 * 1200  # larger frames are rejected (oversize)
    max_message_bytes: int = 16 * 2**20
    map_margin_m: float = 5.0  # a camera this far outside the floor's tiles is rejected (pose outside the map)
    store_retry_s: float = 60.0  # at close, how long writes to an unwritable store are retried before giving up
    # a sharded worker keeps the frames its peers have not committed yet (their status says how far they have), to
    # fuse them again into a dead peer's tiles; past this much the oldest go, counted (replay_overflow)
    replay_mb: float = 512.0
    # a range of tiles without a live owner this long is taken by the live worker with the smallest name
    takeover_after_s: float = 0.5
    # each robot's trail kept for a dashboard opened late: a pose per this many metres moved, at most this many
    trajectory_step_m: float = 0.2
    trajectory_points: int = 2000


@dataclass(frozen=True)
class OccupancyParams:
    """Parking-space occupancy from the vehicle masks (parkingtwin/occupancy.py)."""

    # a space counts as observed when this share of its probes is seen (the others hidden by the cars beside it):
    # 0.25 observed 14 of the 20 spaces along the demo route, 0.1 19, at accuracy 1.0 on two seeds
    # (benchmarks/RESULTS.md, "The twin as seen")
    min_view_share: float = 0.1
    occupied_share: float = 0.5  # ... and as taken when this share of the seen probes is taken
    max_range_m: float = 15.0  # farther views are not trusted to judge a space
    confirm_frames: int = 3  # a change of state needs this many agreeing observations in a row


@dataclass(frozen=True)
class Params:
    map: MapParams = field(default_factory=MapParams)
    geometry: GeometryParams = field(default_factory=GeometryParams)
    tiles: TileParams = field(default_factory=TileParams)
    dynamic: DynamicParams = field(default_factory=DynamicParams)
    fusion: FusionParams = field(default_factory=FusionParams)
    weights: WeightParams = field(default_factory=WeightParams)
    seams: SeamParams = field(default_factory=SeamParams)
    dataset: DatasetParams = field(default_factory=DatasetParams)
    exposure: ExposureParams = field(default_factory=ExposureParams)
    registration: RegistrationParams = field(default_factory=RegistrationParams)
    service: ServiceParams = field(default_factory=ServiceParams)
    occupancy: OccupancyParams = field(default_factory=OccupancyParams)


def to_dict(params: Any) -> dict[str, Any]:
    """Parameters as plain nested dicts (JSON- and zarr-attribute-safe)."""
    return dataclasses.asdict(params)


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in known:
            raise InputError(where, f"unknown parameter {key!r}", f"known: {', '.join(sorted(known))}")
        sub = known[key].default_factory if known[key].default_factory is not dataclasses.MISSING else None
        if sub is not None and dataclasses.is_dataclass(sub):
            if not isinstance(value, dict):
                raise InputError(where, f"[{key}] must be a table")
            value = _from_dict(sub, value, f"{where} [{key}]")
        else:
            value = coerce(cls, key, value, f"{where} {key}")
        kwargs[key] = value
    return cls(**kwargs)


def load_params(path: str | Path | None = None) -> Params:
    """Defaults, overridden by the TOML file at ``path`` when given."""
    if path is None:
        return Params()
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, "parameter file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"not valid TOML: {exc}") from None
    except (IsADirectoryError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not a TOML text file ({exc.__class__.__name__})") from None
    return check_params(_from_dict(Params, data, str(path)), str(path))


def with_overrides(params: Params, section: str, **values: Any) -> Params:
    """A copy with the non-None ``values`` set in ``section`` (how CLI flags land on top of the file)."""
    values = {k: v for k, v in values.items() if v is not None}
    if not values:
        return params
    return dataclasses.replace(params, **{section: dataclasses.replace(getattr(params, section), **values)})


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def to_toml(params: Params) -> str:
    """The parameters as a TOML document, every one of them: an unset one (``None``; TOML has no null) as a
    comment that says so, which reads back as unset."""
    lines = []
    for section, values in to_dict(params).items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" if v is not None else f"# {k} = (unset)" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)

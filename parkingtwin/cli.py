"""The ``parkingtwin`` command. Bad input prints one line naming the input and the fault, and exits with code 2.

The CLI is the application's edge: it is the one core module that reaches into ``parkingtwin.tiles`` (lazily).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

from parkingtwin.tiles.compress import add_codec_flags
from parkingtwin.tiles.formats import export_format, formats_help

from .bags.flags import add_bag_flags
from .errors import InputError
from .options import add_colour_mode_flag, add_json_flag, add_params_flag, emit, params_from_args, pick_device
from .params import ColourMode, load_params, to_dict, to_toml, with_overrides
from .sim.odometry import Drift

__all__ = ["build_parser", "counts_text", "main"]



def _warn(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ARG001
    print(f"warning: {message}", file=sys.stderr)


def _pixels(text: str) -> int:
    """A non-negative pixel count, for argparse (which exits 2 on a bad value)."""
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of pixels (0 or more)")
    return int(text)


def cmd_geometry(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.build import build_geometry, draw_preview

    from .osm.geojson import plan_geojson

    params = params_from_args(args)
    from parkingtwin.tiles.location import is_url, local_name

    store, summary, plan = build_geometry(args.map, args.out, params, progress=not args.json)
    # inside a local store; beside the command for one on object storage (a picture is for a person to open)
    preview = draw_preview(store, local_name(args.out, ".preview.png") if is_url(args.out)
                           else Path(args.out) / "preview.png")
    summary["preview"] = str(preview)
    if args.geojson:
        Path(args.geojson).parent.mkdir(parents=True, exist_ok=True)
        Path(args.geojson).write_text(json.dumps(plan_geojson(plan)))
        summary["geojson"] = args.geojson
    emit(
        args,
        summary,
        [
            f"profile {summary['profile']}: {summary['profile_reason']}",
            f"{summary['profile']} map, level {summary['level']}: {summary['parking_spaces']} parking spaces, "
            f"floor {summary['floor_area_m2']:.0f} m2, "
            f"extent {summary['extent_m'][0]:.1f} x {summary['extent_m'][1]:.1f} m, "
            f"slot width {summary['slot_width_median_m']} m",
            f"{summary['tiles']} tiles, {summary['vertices']} vertices, {summary['faces']} faces, "
            f"{summary['floor_samples'] / 1e6:.1f} M floor + {summary['wall_samples'] / 1e6:.1f} M wall samples "
            f"in {summary['seconds']:.2f} s",
            f"store: {args.out}   preview: {preview}",
        ]
        + ([f"next: parkingtwin export {args.out} --out twin.glb"] if getattr(args, "hint", True) else []),
    )
    return 0


def _add_geometry(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("geometry", help="build the static twin of a map into a tile store")
    p.add_argument("map", help="OSM XML map")
    p.add_argument("--out", required=True, help="tile store (directory or fsspec URL)")
    _map_flags(p)
    p.add_argument("--tile-size", type=float, help="tile edge in metres (16)")
    p.add_argument("--voxel", type=float, help="TSDF voxel in metres (0.10)")
    p.add_argument("--floor-texel", type=float, help="floor sample spacing in metres (0.02)")
    p.add_argument("--geojson", help="also write the parking spaces and structure as GeoJSON")
    add_params_flag(p)
    add_json_flag(p)
    p.set_defaults(func=cmd_geometry)


def cmd_export(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.build import export_store
    from parkingtwin.tiles.store import TileStore
    from parkingtwin.tiles.tileset import Meshes, Textures, parse_origin, write_tileset

    if not args.out and not args.tileset:
        raise InputError("export", "nothing to write", "pass --out FILE.glb|FILE.ply and/or --tileset DIR")
    if args.out:
        export_format(args.out)
    origin = parse_origin(args.origin) if args.origin else None
    if args.origin and not args.tileset:
        raise InputError("--origin", "places a tileset on the Earth, and no --tileset is written", "add --tileset DIR")
    if not 64 <= args.max_texture <= 16384:
        raise InputError("--max-texture", f"{args.max_texture} is not between 64 and 16384 pixels", "e.g. 2048")
    store = TileStore.open(args.store, mode="r+" if args.tileset else "r")
    t0 = time.perf_counter()
    result, lines = {}, []
    if args.out:
        result["mesh"] = export_store(store, args.out, progress=not args.json)
        lines.append(f"wrote {args.out} ({result['mesh']['bytes'] / 1e6:.1f} MB)")
    if args.tileset:
        ts = result["tileset"] = write_tileset(store, args.tileset, origin, max_px=args.max_texture,
                                               textures=Textures(args.textures), meshes=Meshes(args.meshes),
                                               progress=not args.json)
        lines.append(
            f"wrote {ts['path']}: {ts['tiles']} tiles in {ts['levels']} levels ({ts['nodes']} nodes, "
            f"{ts['files_written']} files written); the whole floor at the root: {ts['root_bytes'] / 1e6:.2f} MB, "
            f"at full detail: {ts['leaf_bytes'] / 1e6:.1f} MB"
            + ("" if ts["placed"] else "; not placed on the Earth (a map without lat/lon: pass --origin)")
        )
    result["seconds"] = round(time.perf_counter() - t0, 3)
    emit(args, result, lines)
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a store as GLB / PLY and as a 3D Tiles tileset")
    p.add_argument("store", help="tile store (directory or fsspec URL)")
    p.add_argument("--out", help=formats_help())
    p.add_argument("--tileset", help="directory for a 3D Tiles tileset with levels of detail (tileset.json, GLBs); "
                                     "a second export to it writes only what changed")
    p.add_argument("--origin", help="LAT,LON,HEIGHT[,HEADING]: put the world origin (the site's lower-left corner) "
                                    "there, its +y axis HEADING degrees clockwise from north (default: geodetic maps "
                                    "where their coordinates say, other maps not placed)")
    p.add_argument("--max-texture", type=int, default=2048, help="largest texture side of a coarser level, px")
    add_codec_flags(p)
    add_json_flag(p)
    p.set_defaults(func=cmd_export)


def cmd_store_info(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.store import TileStore

    info = TileStore.open(args.store).info()
    m = info["map"]
    versions = info["versions"]
    lines = [f"store {info['store']} ({info['schema']}, created {info['created']})",
             f"map {m['source']} ({m['profile']}, level {m['level']}), {m['parking_spaces']} parking spaces, "
             f"extent {m['extent_m'][0]} x {m['extent_m'][1]} m",
             f"{info['tiles']} tiles of {info['grid']['size_m']} m, {info['vertices']} vertices, {info['faces']} faces",
             f"{info['tiles_fused']} tiles fused, {info['frames_fused']} tile-frames, "
             f"versions {min(versions.values(), default=0)}..{max(versions.values(), default=0)}",
             f"{(info['bytes_on_disk'] or 0) / 1e6:.1f} MB on disk"]
    emit(args, info, lines)
    return 0


def _add_store(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("store", help="inspect a tile store")
    ssub = p.add_subparsers(dest="store_command", required=True, help="what to do with the store")
    q = ssub.add_parser("info", help="tiles, versions, frames fused, bytes on disk")
    q.add_argument("store")
    add_json_flag(q)
    q.set_defaults(func=cmd_store_info)

    q = ssub.add_parser("merge", help="add another store's fusion state into this one (same lot, disjoint frames)")
    q.add_argument("target")
    q.add_argument("other")
    add_json_flag(q)
    q.set_defaults(func=cmd_store_merge)


def cmd_store_merge(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.merge import merge_into
    from parkingtwin.tiles.store import TileStore

    n = merge_into(TileStore.open(args.target, "r+"), TileStore.open(args.other))
    emit(args, {"tiles_merged": n}, [f"added {n} tiles of {args.other} into {args.target}"])
    return 0


def cmd_bake(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.build import bake_store
    from parkingtwin.tiles.store import TileStore

    t0 = time.perf_counter()
    mode = params_from_args(args).fusion.colour_mode
    done = bake_store(TileStore.open(args.store, "r+"), mode=mode, progress=not args.json)
    emit(args, {"tiles_baked": len(done), "seconds": round(time.perf_counter() - t0, 3)},
          [f"baked {len(done)} dirty tiles"])
    return 0


def _add_bake(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bake", help="bake the dirty tiles of a store into their GLBs (colours, seams smoothed)")
    p.add_argument("store", help="tile store (directory or fsspec URL)")
    add_colour_mode_flag(p, "--mode")
    add_json_flag(p)
    p.set_defaults(func=cmd_bake)


def cmd_sim(args: argparse.Namespace) -> int:
    from .sim import PRESETS, SimOptions, generate

    if args.preset not in PRESETS:
        raise InputError("--preset", f"unknown preset {args.preset!r}", f"use one of {', '.join(PRESETS)}")
    for path in (args.osm, args.trajectory):
        if path and not Path(path).is_file():
            raise InputError(path, "file not found")
    for flag, value, low, high in (("--frames", args.frames, 2, 10**6), ("--width", args.width, 16, 8192),
                                   ("--height", args.height, 16, 8192), ("--seed", args.seed, 0, 2**32 - 1)):
        if value is not None and not low <= value <= high:  # 0 is not "the preset's": leave the flag out for that
            raise InputError(flag, f"{value} is outside {low}..{high}", "leave the flag out for the preset's value")
    params = params_from_args(args)
    options = SimOptions(args.osm, params.map, args.width, args.height, args.pose_noise, args.trajectory,
                         progress=not args.json)
    summary = generate(args.preset, args.out, seed=args.seed, frames=args.frames, options=options)
    emit(
        args,
        summary,
        [
            f"{summary['frames']} frames {summary['width']}x{summary['height']} in {summary['seconds']:.1f} s "
            f"({summary['frames_per_s']:.2f} frames/s), {summary['vehicles']} vehicles, "
            f"{summary['eval_views']} held-out views",
            f"vehicle share mean {summary['vehicle_share_mean']:.1%}, max {summary['vehicle_share_max']:.1%}; "
            "exposure span "
            f"{summary['exposure_span_ev']:.1f} EV; depth sigma at 10 m {summary['depth_sigma_10m'] * 100:.1f} cm",
            *([f"odometry ({summary['pose_noise']}) drifts {d['end_m']:.2f} m ({d['end_percent']:.2f} % of "
               f"{summary['route_m']:.0f} m) and {d['end_yaw_deg']:+.2f} deg by the end; the true poses are in gt/pose"]
              if (d := summary["drift"]) else []),
            f"dataset: {args.out}   look at: {summary['contact_sheet']}",
        ],
    )
    return 0


def _add_sim(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="render a synthetic RGB-D sequence with ground truth (ICPARK dataset layout)")
    p.add_argument("--preset", default="demo", help="tiny | demo | region | full")
    p.add_argument("--osm", help="floor plan to use (default: a generated lot; ICPARK for region and full)")
    _map_flags(p)
    p.add_argument("--seed", type=int, default=0, help="random seed of the lot, cars, route and sensor (0)")
    p.add_argument("--out", required=True, help="the sequence's folder (ICPARK layout; replaced)")
    p.add_argument("--width", type=int, help="image width (default: the preset's, 320 for tiny, 1280 for the others)")
    p.add_argument("--height", type=int, help="image height (default: the preset's, 180 for tiny, 720 for the others)")
    p.add_argument("--frames", type=int, help="frames (default: the preset's)")
    p.add_argument("--trajectory", metavar="FILE",
                   help="follow these camera poses (TUM: t tx ty tz qx qy qz qw per line, the optical frame in the "
                        "floor's world frame) instead of the lanes: a real robot's recorded path")
    p.add_argument(
        "--pose-noise", nargs="?", const="vio", choices=[d.value for d in Drift], metavar="MODEL",
        help="write the poses an odometry would, drifting: vio (about 1 %% of the distance; the default of the bare "
             "flag), wheel (scale, slip in turns), walk (a mild random walk), none; the true poses go to gt/pose",
    )
    add_params_flag(p)
    add_json_flag(p)
    p.set_defaults(func=cmd_sim)


def _reconstruct_store(args: argparse.Namespace, params, dataset: Path):
    """The store ``reconstruct`` fuses into, built from the dataset's map when it is not there yet."""
    from parkingtwin.tiles.build import build_geometry
    from parkingtwin.tiles.location import store_exists
    from parkingtwin.tiles.store import TileStore

    if not store_exists(args.store):
        from .datasets import dataset_map

        record = dataset_map(dataset)
        if record is None or not Path(record["path"]).is_file():
            raise InputError(args.store, f"no store yet, and {dataset} has no map.osm (or map.json) to build one from",
                             "build one from the lot's map: parkingtwin geometry MAP --out STORE")
        level = record.get("level")  # the level the sequence was recorded on, not the map's lowest
        build_geometry(record["path"], args.store,
                       with_overrides(params, "map", level=str(level)) if level is not None else params)
    return TileStore.open(args.store, "r+")


def _reconstruct_flags(args: argparse.Namespace) -> None:
    """Refuse a bad --robot, --workers or --scheduler before any work."""
    if args.robot is not None:
        from parkingtwin.service.messages import valid_name

        if not valid_name(args.robot):
            raise InputError("--robot", f"{args.robot!r} is not 1-64 characters of [A-Za-z0-9._-]")
        if len(args.dataset) > 1:
            raise InputError("--robot", "names the frames of one sequence, and several are given",
                             "leave it out: each sequence is logged under its own identity")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise InputError("--workers", f"{args.workers} is not a worker count from 1 to 256", "e.g. --workers 2")
    if args.workers is not None and args.scheduler:
        raise InputError("--workers", "starts a local cluster, and --scheduler names another", "pass one of them")
    if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://")):
        raise InputError("--scheduler", f"{args.scheduler!r} is not a Dask scheduler address",
                         "e.g. --scheduler tcp://10.0.0.5:8786")
    if args.partitions is not None and not 1 <= args.partitions <= 100_000:
        raise InputError("--partitions", f"{args.partitions} is not a count from 1 to 100000", "e.g. --partitions 8")


def _fuse_datasets(args: argparse.Namespace, store, params, device: str, bag) -> dict:
    """Every dataset fused into ``store``: in this process, or over Dask with --workers / --scheduler."""
    from parkingtwin.tiles.reconstruct import FuseRun, reconstruct

    datasets = [Path(d) for d in args.dataset]
    if args.workers is not None or args.scheduler:
        from parkingtwin.tiles.batch import dask_client, reconstruct_dask

        with dask_client(args.workers, args.scheduler) as (client, threads):
            n = args.partitions or 2 * len(client.scheduler_info()["workers"])
            run = FuseRun(blind=args.blind, cache_mb=2048, device=device, progress=not args.json, bag=bag)
            return reconstruct_dask(datasets, store, client, n, params, run, threads)
    run = FuseRun(args.blind, device=device, progress=not args.json, robot=args.robot, bag=bag)
    runs = [reconstruct(d, store, params, run) for d in datasets]
    if len(runs) == 1:
        return runs[0]
    return {**runs[-1], "frames": sum(r["frames"] for r in runs), "datasets": runs}


def cmd_reconstruct(args: argparse.Namespace) -> int:
    from parkingtwin.memory import peak_rss_mb
    from parkingtwin.tiles.build import bake_store, export_store
    from parkingtwin.tiles.location import local_name

    t0 = time.perf_counter()
    params = params_from_args(args)  # every flag checked before any work
    _reconstruct_flags(args)
    if args.out:
        export_format(args.out)
    device = pick_device(args.device)
    from .bags import is_bag
    from .bags.flags import bag_options

    bag = bag_options(args) if any(is_bag(Path(d)) for d in args.dataset) else None
    if args.no_map:
        return _reconstruct_without_map(args, params, bag)
    if not args.store:
        raise InputError("--store", "is required: the tile store to fuse into (built from the dataset's map.osm "
                         "when missing)", "give --store STORE.zarr, or --no-map for a twin from the depth alone")
    store = _reconstruct_store(args, params, Path(args.dataset[0]))
    result = _fuse_datasets(args, store, params, device, bag)
    t = time.perf_counter()
    parts: dict = {}
    mode = params.fusion.colour_mode
    result["tiles_baked"] = len(bake_store(store, mode=mode, progress=not args.json, parts=parts))
    result["bake_s"] = round(time.perf_counter() - t, 2)
    out = args.out or local_name(args.store, ".glb")
    t = time.perf_counter()
    glb = export_store(store, out, mode=mode, progress=not args.json, parts=parts)
    result |= {"glb": glb["path"], "glb_bytes": glb["bytes"], "export_s": round(time.perf_counter() - t, 2)}
    result["total_s"] = round(time.perf_counter() - t0, 2)
    result["peak_rss_mb_with_export"] = round(peak_rss_mb(), 1)
    emit(args, result, [f"fused {result['frames']} frames at {result['fuse_fps']:.1f} frames/s (decoding apart: "
                         f"{result['decode_ms']:.1f} ms/frame); vehicle mask IoU "
                         + (f"{result['mask_iou']:.3f}" if result.get("mask_iou") is not None else
                            "not scored (the sequence has no GT masks)"),
                         f"store: {args.store}   whole floor: {out}"])
    return 0


def _reconstruct_without_map(args: argparse.Namespace, params, bag) -> int:
    """``reconstruct --no-map``: one recording or folder, its geometry from its depth (:mod:`parkingtwin.tiles.
    mapless`), the GLB written; no store."""
    from parkingtwin.datasets import open_dataset
    from parkingtwin.tiles.location import local_name
    from parkingtwin.tiles.mapless import reconstruct_without_map

    for flag, given in (("--store", args.store), ("--workers", args.workers), ("--scheduler", args.scheduler),
                        ("--robot", args.robot), ("--blind", args.blind or None)):
        if given is not None:
            raise InputError(flag, "does not apply to --no-map (no tile store, one process)", f"leave {flag} out")
    if len(args.dataset) > 1:
        raise InputError("--no-map", f"fuses one recording or folder, and {len(args.dataset)} are given")
    ds = open_dataset(args.dataset[0], params.dataset.camera_height_m, params.dataset.level_camera,
                      params.dataset.photometric, bag)
    out = args.out or local_name(str(args.dataset[0]).rstrip("/"), ".glb")
    if export_format(out).suffix != ".glb":
        raise InputError(out, "a twin without a map is a vertex-coloured GLB", "give --out FILE.glb")
    result = reconstruct_without_map(ds, out, params, params.fusion.colour_mode, progress=not args.json)
    result["params"] = to_dict(params)
    emit(args, result, f"fused {result['frames']} frames without a map: {result['faces']:,} faces, "
                       f"{result['vertices_coloured']:,} of {result['vertices']:,} vertices coloured by the method "
                       f"(depth {result['depth_s']:.1f} s, colour {result['colour_s']:.1f} s); GLB: {out}")
    return 0


def _add_reconstruct(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="fuse ICPARK-layout datasets or ROS recordings into a tile store, bake, "
                                           "write the floor GLB")
    p.add_argument("dataset", nargs="+", help="one or more sequences (directories) or bags of the same floor")
    p.add_argument("--store", help="tile store (built from the dataset's map.osm when missing); required unless "
                                   "--no-map")
    p.add_argument("--no-map", action="store_true",
                   help="no map: the geometry from the frames' depth (TSDF fusion, 5 cm), coloured by the method, "
                        "written as the GLB --out (default DATASET.glb); vehicles stay: nothing says where the floor "
                        "is")
    add_colour_mode_flag(p, "--config")
    p.add_argument("--blind", action="store_true", help="no vehicle filter (the blind baseline)")
    p.add_argument("--robot", help="the name the frames are logged under (default: seq-<hash of the poses>, one per "
                                   "sequence, so that stores of different sequences merge)")
    p.add_argument("--camera-height", type=float, help="put every camera this many metres above the floor (odometry)")
    p.add_argument("--level-camera", action="store_true",
                   help="remove the drift of the poses' roll and pitch, keep the mount's tilt (the first pose's)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                   help="where fusion runs (auto: CUDA when there is a GPU, else CPU)")
    p.add_argument("--max-width", type=_pixels, metavar="PX",
                   help="bin wider frames to at most this width before mask and fusion (default 640; 0: never)")
    p.add_argument("--out", help="the whole floor: " + formats_help() + " (default STORE.glb)")
    p.add_argument("--workers", type=int, help="fuse on a local Dask cluster of this many worker processes")
    p.add_argument("--scheduler", help="fuse on the Dask cluster of this scheduler (tcp://HOST:8786); its workers "
                                       "must reach the datasets and the store (an s3:// store for other hosts)")
    p.add_argument("--partitions", type=int, help="frame partitions for Dask (default: twice the workers)")
    add_params_flag(p)
    add_json_flag(p)
    add_bag_flags(p)
    p.set_defaults(func=cmd_reconstruct)


def cmd_bag_info(args: argparse.Namespace) -> int:
    from .bags.flags import bag_options
    from .bags.info import bag_info

    info = bag_info(args.bag, bag_options(args))
    lines = [f"{info['bag']}: {info['duration_s']:.1f} s, {info['messages']} messages"]
    lines += [
        f"  {t['topic']:<56} {t['type']:<34} {t['count']:>7}  {t['rate_hz']:>7.2f} Hz"
        + (f"  <- {t['use']}" if t["use"] else "")
        for t in info["topics"]
    ]
    if info.get("frames") is not None:
        lines.append(f"frames: {info['frames']} (colour and depth paired, posed from {info['fixed_frame']!r} to "
                     f"{info['camera_frame']!r}); left out: {counts_text(info['skipped'])}")
    emit(args, info, lines)
    if info.get("frames") is None:  # the listing above, then why it gives no frames: as reconstruct would, exit 2
        raise InputError(args.bag, f"gives no frames as it is: {info['problem']}", info.get("hint"))
    return 0


def _add_bag_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bag-info", help="a ROS recording's topics and rates, and the frames reconstruct would take")
    p.add_argument("bag", help="rosbag2 folder, .mcap, .db3, or ROS 1 .bag")
    add_json_flag(p)
    add_bag_flags(p)
    p.set_defaults(func=cmd_bag_info)


def cmd_to_bag(args: argparse.Namespace) -> int:
    from .bags.topics import Camera
    from .bags.write import BagEncoding, write_bag

    if args.depth_skew_ms and not (math.isfinite(args.depth_skew_ms) and abs(args.depth_skew_ms) < 1000):
        raise InputError("--depth-skew-ms", f"{args.depth_skew_ms} is not within 1000 ms")
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames", f"{args.frames} is not a positive number of frames")
    encoding = BagEncoding(Camera(args.camera), args.storage, args.colour, args.depth, args.depth_skew_ms,
                           exposure=not args.no_exposure)
    got = write_bag(args.dataset, args.out, encoding, frames=args.frames, progress=not args.json)
    emit(args, got, [f"wrote {got['frames']} frames as a {got['camera']} robot records them: {got['bag']} "
                      f"({got['bytes'] / 1e6:.1f} MB); the odom frame in the world: {got['bag']}.world_from_odom.txt"])
    return 0


def _add_to_bag(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("to-bag", help="write an ICPARK-layout sequence as a ROS recording (as a ZED or RealSense "
                                      "robot records one)")
    p.add_argument("dataset", help="an ICPARK-layout sequence folder")
    p.add_argument("--out", required=True, help="the recording (a rosbag2 folder; FILE.bag for ROS 1)")
    p.add_argument("--camera", choices=["zed", "realsense", "generic"], default="zed", help="topic layout (zed)")
    p.add_argument(
        "--storage", choices=["mcap", "sqlite3", "ros1"], default="mcap", help="mcap (default), sqlite3, ros1"
    )
    p.add_argument(
        "--colour",
        choices=["jpeg", "png", "raw"],
        default="jpeg",
        help="colour: compressed jpeg (default), png, or raw",
    )
    p.add_argument("--depth", choices=["32FC1", "16UC1", "compressedDepth"], default="32FC1", help="depth (32FC1)")
    p.add_argument("--frames", type=int, help="the first N frames (default: all)")
    p.add_argument("--depth-skew-ms", type=float, default=0.0, help="depth stamps this late against the colour's")
    p.add_argument("--no-exposure", action="store_true",
                   help="leave out the driver's exposure metadata (RealSense: .../color/metadata; a recording that did "
                        "not record it): the reader then self-calibrates")
    add_json_flag(p)
    p.set_defaults(func=cmd_to_bag)


def cmd_eval(args: argparse.Namespace) -> int:
    import tempfile

    from parkingtwin.tiles.build import export_store
    from parkingtwin.tiles.evaluate import evaluate
    from parkingtwin.tiles.glb_view import GlbRenderer, score_as_seen
    from parkingtwin.tiles.store import TileStore

    store = TileStore.open(args.store)
    result = evaluate(args.dataset, store, out_dir=args.views)
    with tempfile.TemporaryDirectory() as tmp:  # the twin as a user gets it: its exported GLB, the whole frame
        mode = ColourMode.of(result["mode"] or "C")
        glb = Path(export_store(store, Path(tmp) / "twin.glb", mode=mode)["path"]).read_bytes()
    result |= score_as_seen(args.dataset, GlbRenderer(glb), out_dir=args.views)
    emit(args, result, [
        f"PSNR {result['psnr']:.2f} dB  SSIM {result['ssim']:.3f}  completeness {result['completeness']:.1%}"
        f"  mask IoU {result['mask_iou']}  ({result['views']} held-out views, config {result['mode']})",
        f"as seen (the exported GLB, whole frame, no gain): PSNR {result['psnr_glb']:.2f} dB, "
        f"{result['psnr_glb_in_range']:.2f} dB within 20 m, SSIM {result['ssim_glb']:.3f}; after one gain per "
        f"channel for the whole twin: {result['psnr_glb_in_range_gain']:.2f} dB within 20 m, "
        f"SSIM {result['ssim_glb_gain']:.3f}"])
    return 0


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="the twin at the dataset's held-out views against its GT: PSNR, SSIM, completeness")
    p.add_argument("dataset", help="the sequence folder whose held-out views and GT score the twin")
    p.add_argument("--store", required=True, help="the tile store the sequence was fused into")
    p.add_argument("--views", help="also write side-by-side pictures of the first views here")
    add_json_flag(p)
    p.set_defaults(func=cmd_eval)


def cmd_paper_tables(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.paper import paper_tables

    r = paper_tables(args.dataset, args.out, params_from_args(args), progress=not args.json)
    emit(args, {k: {m: v.get(m) for m in ("psnr", "ssim", "completeness", "vertices")} for k, v in r.items()},
          [f"wrote {args.out}/table1.md, table2.md, table3.md and results.json"])
    return 0


def _add_paper_tables(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("paper-tables", help="the paper's three tables measured on a sim dataset, paper figures beside")
    p.add_argument("dataset", help="a sim sequence folder (with its GT)")
    p.add_argument("--out", required=True, help="folder for the tables and their stores")
    add_params_flag(p)
    add_json_flag(p)
    p.set_defaults(func=cmd_paper_tables)


def cmd_occupancy(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.occupancy import occupancy_geojson
    from parkingtwin.tiles.store import TileStore

    g = occupancy_geojson(TileStore.open(args.store))
    if args.geojson:
        Path(args.geojson).parent.mkdir(parents=True, exist_ok=True)
        Path(args.geojson).write_text(json.dumps(g))
    c = g["counts"]
    emit(args, {"counts": c, "changes": g["changes"], "geojson": args.geojson},
          [f"{len(g['features'])} spaces: {c['occupied']} occupied, {c['free']} free, {c['unknown']} unknown "
           f"({g['changes']} changes recorded)" + (f"; wrote {args.geojson}" if args.geojson else "")])
    return 0


def _add_occupancy(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("occupancy", help="parking-space occupancy of a store (from reconstruct or the live worker)")
    p.add_argument("store", help="tile store (directory or fsspec URL)")
    p.add_argument("--geojson", help="write the spaces with their state as GeoJSON (map coordinates)")
    add_json_flag(p)
    p.set_defaults(func=cmd_occupancy)


def cmd_params(args: argparse.Namespace) -> int:
    print(to_toml(load_params(args.params)), end="")
    return 0


def _add_params(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("params", help="print the parameters (defaults, or a TOML file's) as TOML")
    add_params_flag(p)
    p.set_defaults(func=cmd_params)


def _check_demo_flags(args: argparse.Namespace) -> None:
    if not 1 <= args.robots <= 64:
        raise InputError("--robots", f"{args.robots} robots: the demo runs 1 to 64")
    if not (math.isfinite(args.rate) and 0.1 <= args.rate <= 1000):
        raise InputError("--rate", f"{args.rate!r} is not a number of frames per second from 0.1 to 1000")
    if not 0 <= args.port <= 65535:
        raise InputError("--port", f"{args.port} is not a TCP port (0 for any free one)")
    for flag, value in (("--width", args.width), ("--height", args.height)):
        if not 16 <= value <= 8192:
            raise InputError(flag, f"{value} pixels is outside 16..8192")
    if args.frames is not None and args.frames < 2 * args.robots:
        raise InputError("--frames", f"{args.frames} frames for {args.robots} robots: at least 2 per robot")
    if args.frames is not None and args.frames < 6:  # the sim writes held-out views for more than 5 frames
        raise InputError("--frames", f"{args.frames} frames: the demo scores the twin at held-out views, which a "
                         "sequence of at least 6 frames has")


def counts_text(counts: dict | int | None) -> str:
    """Counts by reason as a reader wants them: ``3 (queue_full 2, oversize 1)``, ``0``; not a Python dict."""
    if not isinstance(counts, dict):
        return str(counts or 0)
    total = sum(int(v) for v in counts.values())
    return f"{total} ({', '.join(f'{k} {v}' for k, v in counts.items())})" if total else "0"


def _occupancy_text(o: dict) -> str:
    if not o or o.get("occupancy_accuracy") is None:
        return "occupancy: no space observed"
    return (f"occupancy accuracy {o['occupancy_accuracy']:.3f} ({o.get('occupancy_observed')} of "
            f"{o.get('occupancy_spaces')} spaces observed)")


def _demo_lines(args: argparse.Namespace, r: dict) -> list[str]:
    return [f"{r['frames_sent']} frames sent by {args.robots} robots, {r['frames_fused']} fused, "
            f"{counts_text(r['drops'])} dropped, "
            f"{counts_text(r['rejects'])} rejected; {r['tiles_published']} tile updates published, "
            f"fusion {r['fuse_ms']:.0f} ms/frame, "
            f"frame-to-tile-update latency p50 {r['latency_ms']['p50']} ms, p95 {r['latency_ms']['p95']} ms "
            f"(the worker {r['state']} at the end; load average {' '.join(map(str, r['load_average']))})",
            f"twin at the held-out views: PSNR {r['psnr']:.2f} dB, SSIM {r['ssim']:.3f}, "
            f"completeness {r['completeness']:.1%}; {_occupancy_text(r['occupancy'])} ({r['seconds']:.0f} s in all)",
            f"look at: {r['glb']} (whole floor: Blender, Unity, Unreal), {r['tiles_dir']}/ (one GLB per tile), "
            f"{r['dataset']}/contact_sheet.png (the frames)"]


def cmd_demo(args: argparse.Namespace) -> int:
    """The embedded default: the live service on loopback (sim dataset, two robots, worker, watcher, dashboard), then
    the whole-floor GLB and its figures."""
    import threading

    from parkingtwin.service.demo import DemoOptions, open_dashboard, run_demo

    _check_demo_flags(args)
    dash: dict = {}

    def on_ready(session, endpoint: str) -> None:
        dash.update(open_dashboard(endpoint, args.port))
        print(f"dashboard: {dash['url']} (open it in a browser to watch the twin grow)", file=sys.stderr, flush=True)

    done = False
    try:
        options = DemoOptions(args.preset, args.width, args.height, args.frames, args.robots, args.rate, args.json)
        r = run_demo(args.out, options, params_from_args(args), on_ready=on_ready)
        done = True
    except RuntimeError as exc:  # a part of the demo failed: it has stopped every part; say which and why
        print(f"parkingtwin: error: demo: {exc}", file=sys.stderr)
        return 1
    finally:
        if "close" in dash and not (done and args.stay):  # the dashboard ends with the demo, or it never exits
            dash.pop("close")()
    r["dashboard"] = dash.get("url")
    emit(args, r, _demo_lines(args, r))
    if args.stay and dash:
        print(f"the dashboard keeps serving the final twin at {dash['url']}; Ctrl-C to stop", file=sys.stderr,
              flush=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass
    if "close" in dash:
        dash["close"]()
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the embedded default: the live service on loopback, two robots, one worker")
    p.add_argument("--out", default="out/demo", help="output directory (out/demo)")
    p.add_argument("--preset", default="demo", help="sim preset (demo; tiny for a quick look)")
    p.add_argument("--width", type=int, default=320, help="frame width (320)")
    p.add_argument("--height", type=int, default=180, help="frame height (180)")
    p.add_argument("--frames", type=int, help="frames (default: the preset's)")
    p.add_argument("--robots", type=int, default=2, help="robots replaying parts of the route at once (2)")
    p.add_argument("--rate", type=float, default=8.0, help="frames per second per robot (8)")
    p.add_argument("--port", type=int, default=8080, help="dashboard HTTP port (8080; another free one if taken)")
    p.add_argument("--stay", action="store_true", help="keep the dashboard serving after the run, until Ctrl-C")
    add_params_flag(p)
    add_json_flag(p)
    p.set_defaults(func=cmd_demo)


def _map_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", help="tag profile: auto (default), osm, icpark, lanelet2, autoware, or FILE.toml "
                                     "(the form of parkingtwin/osm/schemes/*.toml)")
    p.add_argument("--level", help="level of a multi-level map (default: the lowest)")
    p.add_argument(
        "--units",
        choices=["auto", "local", "geodetic", "map"],
        help="coordinate units (default: local_x/local_y metres where every node has them, else the profile's)",
    )
    p.add_argument("--metres-per-unit", type=float, help="scale of a map in map units")
    p.add_argument("--slot-width", type=float, help="median parking-space short side used to scale map units (2.5 m)")
    p.add_argument("--bbox", type=_bbox, metavar="X0,Y0,X1,Y1",
                   help="crop a site or town map to this box: the map's coordinates, lon/lat degrees (west, south, "
                        "east, north) for a geodetic map")
    p.add_argument("--around-parking", type=float, nargs="?", const=10.0, metavar="MARGIN_M",
                   help="crop a site or town map to its parking area with the most spaces and this margin around it "
                        "(10 m when no margin is given)")


def _bbox(text: str) -> tuple[float, ...]:
    """``--bbox X0,Y0,X1,Y1`` as four numbers (their order is checked with the parameters)."""
    try:
        box = tuple(float(v) for v in text.split(","))
    except ValueError:
        box = ()
    if len(box) != 4:
        raise argparse.ArgumentTypeError(f"{text!r} is not four numbers X0,Y0,X1,Y1")
    return box


def build_parser() -> argparse.ArgumentParser:
    """Every ``parkingtwin`` subcommand with its flags (the service's are added by ``service.commands``)."""
    from parkingtwin.service.commands import add_commands

    ap = argparse.ArgumentParser(prog="parkingtwin", description=__doc__.splitlines()[0])
    ap.add_argument("--version", action="version", version=f"parkingtwin {__import__('parkingtwin').__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    for add in (_add_geometry, _add_export, _add_store, _add_bake, _add_sim, _add_reconstruct, _add_bag_info,
                _add_to_bag, _add_eval, _add_occupancy, _add_paper_tables, _add_params, add_commands, _add_demo):
        add(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run one command; bad input is one line on stderr and exit code 2."""
    args = build_parser().parse_args(argv)
    warnings.showwarning = _warn
    try:
        return args.func(args)
    except InputError as exc:
        print(f"parkingtwin: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

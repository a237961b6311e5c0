"""The service's commands: ``worker``, ``robot``, ``watch``, ``assemble``, ``view-tileset`` (added to the
``parkingtwin`` CLI).

Each has the zenoh examples' shape: flags parsed outside, ``with zenoh.open(conf) as session:`` inside.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from pathlib import Path

from parkingtwin.bags.flags import add_bag_flags
from parkingtwin.errors import InputError
from parkingtwin.options import (
    add_colour_mode_flag,
    add_json_flag,
    add_params_flag,
    emit,
    params_from_args,
    pick_device,
)
from parkingtwin.tiles.compress import add_codec_flags
from parkingtwin.tiles.formats import export_format, formats_help

from .acks import AckPolicy
from .session import add_zenoh_args

__all__ = ["add_commands"]


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def cmd_worker(args: argparse.Namespace) -> int:
    import zenoh

    from parkingtwin.tiles.store import TileStore

    from .session import config_from_args
    from .shards import parse_shard
    from .worker import Worker, WorkerOptions, share_cores

    shard = parse_shard(args.shard) if args.shard else None
    peers = _shard_peers(args)
    store = TileStore.open(args.store, "r+")
    share_cores(pick_device(args.device))
    params = params_from_args(args)
    conf = config_from_args(args)
    # zenoh itself drops messages over twice the limit before it reassembles them (the link stays up), so memory is
    # bounded by the configuration; the worker counts those between the limit and twice it as oversize rejects
    conf.insert_json5("transport/link/rx/max_message_size", str(2 * params.service.max_message_bytes))
    robots = frozenset(args.robots.split(",")) if args.robots else None
    stop = _stop_on_signals()
    with zenoh.open(conf) as session:
        options = WorkerOptions(args.name, pick_device(args.device), params, robots, shard=shard, shard_peers=peers)
        worker = Worker(session, store, args.site, args.floor, options)
        with worker:
            resumed = sum(1 for e in worker.manifest.values() if e["version"])
            emit(args, {"event": "ready", "worker": args.name, "key": worker.keys.base, "tiles": len(worker.manifest),
                          "tiles_resumed": resumed, **worker.shard_status()},
                   f"worker {args.name} serving {worker.keys.base}: {len(worker.manifest)} tiles, {resumed} resumed "
                   f"from the store; frames on {worker.keys.frames()}")
            try:
                worker.run(stop, args.idle_exit)
            except RuntimeError as exc:  # a part of the worker died: it says which, and exits non-zero
                print(f"parkingtwin: error: worker {args.name}: {exc}", file=sys.stderr, flush=True)
                return 1
        emit(args, {"event": "closed", **worker.status_message()},
               f"worker {args.name} closed: {worker.stats.fused} frames fused, drops {dict(worker.stats.drops)}, "
               f"rejects {dict(worker.stats.rejects)}")
    return 0


def _shard_peers(args: argparse.Namespace) -> frozenset[str] | None:
    """``--shard-peers a,b``: the floor's workers by name (with --shard; valid names, this worker's among them)."""
    if not args.shard_peers:
        return None
    from .messages import valid_name

    names = frozenset(n.strip() for n in args.shard_peers.split(",") if n.strip())
    if not args.shard:
        raise InputError("--shard-peers", "names the workers that share a floor, and --shard is not given",
                         "give --shard i/n or auto as well")
    bad = sorted(n for n in names if not valid_name(n))
    if bad or args.name not in names:
        raise InputError("--shard-peers", f"{bad[0]!r} is not 1-64 characters of [A-Za-z0-9._-]" if bad else
                         f"does not name this worker ({args.name!r})", "e.g. --name wa --shard-peers wa,wb")
    return names


def _add_worker(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("worker", help="fuse the frames robots publish into the tile store; publish tile updates")
    p.add_argument("--store", required=True, help="tile store the worker fuses into (directory or fsspec URL)")
    _floor_flags(p)
    p.add_argument("--name", default="worker", help="worker name (status key and liveliness token)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                   help="where fusion runs (auto: CUDA when there is a GPU, else CPU)")
    add_colour_mode_flag(p)
    p.add_argument("--robots", help="comma-separated robot ids to accept (default: any)")
    p.add_argument("--shard", help="share the floor with other workers: i/n owns the i-th of n tile ranges, auto takes "
                                   "the ranges nobody holds (or stands by); either takes a dead worker's ranges")
    p.add_argument("--shard-peers", metavar="NAMES",
                   help="comma-separated names of the floor's workers, this one's included: owner tokens of any other "
                        "name are ignored (in peer mode nothing authenticates them; behind routers the ACL does)")
    p.add_argument("--idle-exit", type=float, help="exit this many seconds after the last robot left (no robot "
                   "connected, no frame): a worker no robot has reached yet waits for one")
    add_params_flag(p, "TOML parameter file ([service] section: queue, bake_every_s, limits)")
    add_json_flag(p)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_worker)


def cmd_robot(args: argparse.Namespace) -> int:
    import zenoh

    from .keys import Keys
    from .messages import valid_name
    from .robot import ReplayOptions, replay
    from .session import config_from_args

    for flag, value in (("--robot", args.robot), ("--site", args.site), ("--floor", args.floor)):
        if not valid_name(value):
            raise InputError(flag, f"{value!r} is not 1-64 characters of [A-Za-z0-9._-]",
                             "it is a zenoh key chunk and the frame's identity")
    try:
        rate = None if args.rate == "max" else float(args.rate)
    except ValueError:
        rate = -1.0
    if rate is not None and not (math.isfinite(rate) and 0.001 <= rate <= 10_000):
        raise InputError("--rate", f"{args.rate!r} is not a number of frames per second from 0.001 to 10000, or max")
    if not 1 <= args.loops <= 10**6:
        raise InputError("--loops", f"{args.loops} is not a number of replays from 1 to 1000000")
    if not (math.isfinite(args.wait) and 0 < args.wait <= 86_400):
        raise InputError("--wait", f"{args.wait!r} is not a number of seconds above 0 and at most a day")
    frames = None
    if args.frames:
        try:
            a, b = (int(x) for x in args.frames.split(":"))
        except ValueError:
            raise InputError("--frames", f"{args.frames!r} is not START:STOP", "e.g. --frames 0:300") from None
        if not 0 <= a < b:
            raise InputError("--frames", f"{args.frames!r} is empty or negative", "START:STOP with 0 <= START < STOP")
        frames = range(a, b)
    from parkingtwin.bags import is_bag
    from parkingtwin.bags.flags import bag_options

    bag = bag_options(args) if is_bag(args.dataset) else None
    with zenoh.open(config_from_args(args)) as session:
        options = ReplayOptions(rate, frames, args.colour, args.wait, progress=not args.json, loops=args.loops,
                                camera_height_m=args.camera_height, level=args.level_camera, bag=bag,
                                photometric=not args.raw, acks=ack_policy(args))
        result = replay(session, args.dataset, Keys(args.site, args.floor), args.robot, options)
    over = f"; {result['oversize']} over the message limit, not sent" if result["oversize"] else ""
    emit(args, result, f"robot {args.robot}: sent {result['frames_sent']} frames in {result['seconds']:.1f} s "
                         f"({result['fps']:.1f} frames/s, {result['kb_per_frame']:.0f} KB/frame){over}; "
                         f"{held_line(result['acks'], args.ack_wait)}")
    return 0


def ack_policy(args: argparse.Namespace) -> AckPolicy:
    """``--ack-wait``, ``--resend-after`` and ``--keep-mb`` as an :class:`AckPolicy` (InputError naming a bad one)."""
    for flag, value, top in (("--ack-wait", args.ack_wait, 86_400), ("--resend-after", args.resend_after, 3600),
                             ("--keep-mb", args.keep_mb, 65_536)):
        if not (math.isfinite(value) and 0 <= value <= top):
            raise InputError(flag, f"{value!r} is not a number from 0 to {top}")
    if args.resend_after < 0.5:
        raise InputError("--resend-after", f"{args.resend_after!r} s would send frames again faster than the "
                         "workers commit", "give at least 0.5 (seconds)")
    return AckPolicy(resend_after_s=args.resend_after, wait_s=args.ack_wait,
                     keep_mb=args.keep_mb if args.keep_mb > 0 else None)


def held_line(acks: dict, wait_s: float) -> str:
    """What became of the frames sent, in one line."""
    if acks["unacked"] or acks["forgotten"]:
        return (f"{acks['unacked'] + acks['forgotten']} not known to be held by the service after {wait_s:g} s "
                f"({acks['resent']} sent again): its workers' status says why")
    return f"every frame held by the service ({acks['resent']} sent again, {acks['refused']} refused)"


def _add_robot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robot", help="replay a dataset or a ROS recording as a robot publishing frames")
    p.add_argument("dataset", help="ICPARK-layout folder, or a ROS recording (rosbag2 folder, .mcap, .db3, .bag)")
    p.add_argument("--robot", required=True, help="robot id ([A-Za-z0-9._-])")
    _floor_flags(p)
    p.add_argument("--rate", default="30", help="frames per second, or max (30)")
    p.add_argument("--frames", help="START:STOP frame range (default: all)")
    p.add_argument("--colour", choices=["jpeg", "png"], default="jpeg", help="colour codec (jpeg)")
    p.add_argument("--raw", action="store_true",
                   help="send the colour as recorded, without the dataset's exposure.txt and vignette.png (as a "
                        "camera without them; the worker estimates the exposure)")
    p.add_argument("--loops", type=int, default=1, help="replay the frames this many times (soak tests)")
    p.add_argument("--camera-height", type=float, help="put every camera this many metres above the floor (odometry)")
    p.add_argument("--level-camera", action="store_true",
                   help="remove the drift of the poses' roll and pitch, keep the mount's tilt (the first pose's)")
    p.add_argument("--wait", type=float, default=30.0, help="seconds to wait for a worker (30)")
    add_ack_flags(p)
    add_json_flag(p)
    add_zenoh_args(p)
    add_bag_flags(p)
    p.set_defaults(func=cmd_robot)


def add_ack_flags(p: argparse.ArgumentParser) -> None:
    d = AckPolicy()
    p.add_argument("--ack-wait", type=float, default=d.wait_s,
                   help=f"at the end, seconds to wait until the workers' commits hold every frame ({d.wait_s:g}; 0: "
                        "do not wait)")
    p.add_argument("--resend-after", type=float, default=d.resend_after_s,
                   help=f"send a frame again when no commit holds it this many seconds after it went out "
                        f"({d.resend_after_s:g})")
    p.add_argument("--keep-mb", type=float, default=d.keep_mb,
                   help=f"megabytes of frames kept for sending again ({d.keep_mb:g}; the oldest go past it; 0: "
                        "keep none, send each frame once)")


def _ros_checks(args: argparse.Namespace) -> None:
    from .messages import valid_name

    for flag, value in (("--robot", getattr(args, "robot", "r")), ("--site", args.site), ("--floor", args.floor)):
        if not valid_name(value):
            raise InputError(flag, f"{value!r} is not 1-64 characters of [A-Za-z0-9._-]")
    if not 0 <= args.domain_id <= 232:  # ROS 2's domain ids
        raise InputError("--domain-id", f"{args.domain_id} is not a ROS domain id (0..232)")


def cmd_ros_robot(args: argparse.Namespace) -> int:
    import zenoh

    from parkingtwin.bags.flags import bag_options

    from .keys import Keys
    from .ros import RosBridge, RosNaming
    from .session import config_from_args

    _ros_checks(args)
    options, stop = bag_options(args), _stop_on_signals()
    with zenoh.open(config_from_args(args)) as session:
        naming = RosNaming(args.keys, args.domain_id, args.namespace)
        bridge = RosBridge(session, Keys(args.site, args.floor), args.robot, options, naming, args.colour,
                           acks=ack_policy(args))
        emit(args, {"event": "ready", "robot": args.robot, "topics": bridge.topics},
               f"ros-robot {args.robot}: {args.keys} topics {bridge.topics} -> {bridge.keys.frames(args.robot)}")
        t0 = time.monotonic()
        try:
            while not stop.is_set():
                bridge.step()
                now = time.monotonic()
                if args.seconds and now - t0 > args.seconds:
                    break
                # idle after the topics' last image: a bridge whose player starts late (a loaded machine) waits for it
                if args.idle_exit and bridge.last_colour is not None and now - bridge.last_colour > args.idle_exit:
                    break
            status = {**bridge.status(), "acks": bridge.finish()}
        finally:
            bridge.close()
    emit(args, {"event": "closed", **status},
           f"ros-robot {args.robot}: sent {status['sent']} frames; received {status['received']}; dropped "
           f"{status['dropped'] or 'none'}; rejects {status['rejects'] or 'none'}; "
           f"{held_line(status['acks'], args.ack_wait)}")
    return 0


def _add_ros_robot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ros-robot", help="a robot's ROS 2 camera topics over zenoh (rmw_zenoh or zenoh-bridge-ros2dds) "
                                         "published as its ParkingTwin frames")
    p.add_argument("--robot", required=True, help="robot id ([A-Za-z0-9._-])")
    _floor_flags(p)
    _ros_flags(p)
    p.add_argument("--namespace", help="the camera driver's namespace (default: the preset's, e.g. /zed/zed_node)")
    p.add_argument("--colour", choices=["jpeg", "png"], default="jpeg", help="colour codec of the frames sent (jpeg)")
    p.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--idle-exit", type=float, help="exit this many seconds after the last colour image (before the "
                   "first, it waits)")
    add_ack_flags(p)
    add_json_flag(p)
    add_zenoh_args(p)
    add_bag_flags(p)
    p.set_defaults(func=cmd_ros_robot)


def cmd_ros_play(args: argparse.Namespace) -> int:
    import zenoh

    from .ros_play import play
    from .session import config_from_args

    _ros_checks(args)
    speed = None if args.speed == "max" else float(args.speed) if args.speed.replace(".", "", 1).isdigit() else -1
    if speed is not None and not speed > 0:
        raise InputError("--speed", f"{args.speed!r} is not a positive factor of the recorded pace, or max")
    with zenoh.open(config_from_args(args)) as session:
        got = play(session, args.bag, args.keys, args.domain_id, speed, args.wait, progress=not args.json)
    emit(args, got, f"played {sum(got['sent'].values())} messages of {args.bag} in {got['seconds']:.1f} s")
    return 0


def _add_ros_play(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ros-play", help="put a recording's topics on zenoh as a ROS 2 robot's (to try ros-robot)")
    p.add_argument("bag", help="rosbag2 folder, .mcap, .db3, or ROS 1 .bag")
    _floor_flags(p)
    _ros_flags(p)
    p.add_argument("--speed", default="1", help="factor of the recorded pace, or max (1)")
    p.add_argument("--wait", type=float, default=30.0, help="seconds to wait for a subscriber (30)")
    add_json_flag(p)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_ros_play)


def cmd_watch(args: argparse.Namespace) -> int:
    import zenoh
    from tqdm import tqdm

    from .keys import Keys
    from .session import config_from_args
    from .watch import Watcher

    stop = _stop_on_signals()
    end = time.monotonic() + args.seconds if args.seconds else None
    with zenoh.open(config_from_args(args)) as session:
        w = Watcher(session, Keys(args.site, args.floor), args.out, tileset=args.tileset).start()
        try:
            with tqdm(desc="tiles", unit="update", disable=args.json) as bar:
                while not stop.is_set() and (end is None or time.monotonic() < end):
                    done = w.poll(0.5)
                    bar.update(len(done))
                    if done:
                        bar.set_postfix_str(" ".join(f"{t}@v{v}" for t, v in done[-4:]))
            if args.tileset and w.write_tileset() is None:  # the last updates' tileset, whatever the 2 s schedule
                print(f"parkingtwin: warning: watch: no worker's manifest answered: no tileset.json in {args.out}",
                      file=sys.stderr, flush=True)
        except OSError as exc:  # the folder went away or filled up: the watcher cannot do its one job
            print(f"parkingtwin: error: watch: cannot write into {args.out} ({exc.strerror or exc}); "
                  f"{len(w.tiles)} tiles were written", file=sys.stderr, flush=True)
            return 1
        finally:
            w.close()
    emit(args, {"tiles": len(w.tiles), "updates": w.updates, "rejects": w.rejects, "out": str(args.out)},
           f"{len(w.tiles)} tiles in {args.out} ({w.updates} updates)")
    return 0


def _add_watch(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("watch", help="keep the newest GLB of every tile in a folder as updates arrive")
    p.add_argument("--out", default="tiles", help="folder (tiles)")
    p.add_argument("--tileset", action="store_true",
                   help="also keep a 3D Tiles tileset.json (levels of detail) over the tiles in the folder, rebuilt "
                        "every 2 s while tiles change (parkingtwin view-tileset FOLDER shows it)")
    _floor_flags(p)
    p.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C)")
    add_json_flag(p)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_watch)


def _assemble_round(args: argparse.Namespace, origin, last: dict | None) -> tuple[dict, dict]:
    """One round of ``assemble``: the whole-floor file unless no tile changed since ``last`` (tile -> version), and
    the tileset's changed nodes. Returns what was done and the versions it saw."""
    from parkingtwin.tiles.build import export_store
    from parkingtwin.tiles.store import TileStore
    from parkingtwin.tiles.tileset import Meshes, Textures, write_tileset

    t0 = time.perf_counter()
    store = TileStore.open(args.store, "r+" if args.tileset else "r")  # reopened: the worker commits meanwhile
    versions = {f"{t[0]}_{t[1]}": int(store.state_info(t).get("version", 0)) for t in store.tiles}
    r: dict = {}
    mode = params_from_args(args).fusion.colour_mode
    if args.out:
        unchanged = versions == last and Path(args.out).exists()
        r["mesh"] = {"path": args.out, "unchanged": True} if unchanged else export_store(
            store, args.out, mode=mode, progress=not args.json)
    if args.tileset:
        r["tileset"] = write_tileset(store, args.tileset, origin, mode, textures=Textures(args.textures),
                                     meshes=Meshes(args.meshes), progress=not args.json)
    r["seconds"] = round(time.perf_counter() - t0, 2)
    return r, versions


def _assemble_line(r: dict) -> str:
    out = []
    if "mesh" in r:
        m = r["mesh"]
        out.append(f"{m['path']} unchanged" if m.get("unchanged") else f"wrote {m['path']} ({m['bytes'] / 1e6:.1f} MB)")
    if "tileset" in r:
        t = r["tileset"]
        out.append(f"{t['path']}: {t['nodes_built']} of {t['nodes']} nodes rebuilt, {t['files_written']} files written")
    return "; ".join(out) + f" in {r['seconds']:.1f} s"


def cmd_assemble(args: argparse.Namespace) -> int:
    from parkingtwin.tiles.tileset import parse_origin

    if args.every is not None and not (math.isfinite(args.every) and 0 < args.every <= 7 * 24 * 60):
        raise InputError("--every", f"{args.every!r} is not a number of minutes above 0 and at most a week (10080)",
                         "e.g. --every 10")
    if not args.out and not args.tileset:
        raise InputError("assemble", "nothing to write", "pass --out FILE.glb|FILE.ply and/or --tileset DIR")
    if args.out:
        export_format(args.out)
    if args.origin and not args.tileset:
        raise InputError("--origin", "places a tileset on the Earth, and no --tileset is written", "add --tileset DIR")
    origin = parse_origin(args.origin) if args.origin else None
    stop = _stop_on_signals()
    rounds, last = 0, None
    while True:
        try:
            r, last = _assemble_round(args, origin, last)
        except (OSError, KeyError, InputError) as exc:
            if not rounds:
                raise
            print(f"parkingtwin: error: assemble: round {rounds + 1} failed: {args.store}, {args.out or args.tileset} "
                  f"is no longer usable ({exc.__class__.__name__}: {exc})", file=sys.stderr, flush=True)
            return 1
        rounds += 1
        emit(args, r, _assemble_line(r))
        if not args.every or stop.wait(args.every * 60):
            return 0


def _add_assemble(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("assemble", help="the whole-floor GLB and/or the tileset from the live store, once or every "
                                        "N minutes (only what changed is rebuilt)")
    p.add_argument("store", help="tile store (directory or fsspec URL)")
    p.add_argument("--out", help=formats_help())
    p.add_argument("--tileset", help="directory for the 3D Tiles tileset (levels of detail)")
    p.add_argument("--origin", help="LAT,LON,HEIGHT[,HEADING] for the tileset (see: parkingtwin export --help)")
    add_codec_flags(p)
    p.add_argument("--every", type=float, help="repeat every this many minutes")
    add_colour_mode_flag(p)
    add_json_flag(p)
    p.set_defaults(func=cmd_assemble)


def cmd_view_tileset(args: argparse.Namespace) -> int:
    from .viewer import serve_tileset

    if not (Path(args.dir) / "tileset.json").is_file():
        raise InputError(args.dir, "holds no tileset.json", "write one with: parkingtwin export STORE --tileset DIR")
    try:
        httpd = serve_tileset(args.dir, port=args.port)
    except FileNotFoundError as exc:
        raise InputError("CesiumJS", str(exc), "run ./install.sh") from None
    except OSError as exc:
        raise InputError(f"--port {args.port}", f"cannot listen ({exc.strerror})", "pick another --port") from None
    url = f"http://127.0.0.1:{httpd.server_address[1]}/"
    emit(args, {"event": "ready", "url": url}, f"tileset viewer (CesiumJS) for {args.dir}: {url}")
    _stop_on_signals().wait()
    httpd.shutdown()
    return 0


def _add_view_tileset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view-tileset", help="view a tileset directory in CesiumJS (served on 127.0.0.1)")
    p.add_argument("dir", help="the directory of tileset.json (parkingtwin export/assemble --tileset DIR)")
    p.add_argument("--port", type=int, default=8090, help="HTTP port on 127.0.0.1 (8090; 0: any free port)")
    add_json_flag(p)
    p.set_defaults(func=cmd_view_tileset)


def cmd_dashboard(args: argparse.Namespace) -> int:
    import zenoh

    from .dashboard import Gateway, serve, serve_until
    from .keys import Keys
    from .session import config_from_args

    stop = _stop_on_signals()
    with zenoh.open(config_from_args(args)) as session:
        gw = Gateway(session, Keys(args.site, args.floor)).start()
        try:
            httpd = serve(gw, args.host, args.port)
        except OSError as exc:
            raise InputError(f"--port {args.port}", f"cannot listen ({exc.strerror})", "pick another --port") from None
        url = f"http://{args.host}:{httpd.server_address[1]}/"
        emit(args, {"event": "ready", "url": url, "tiles": len(gw.tiles)},
               f"dashboard for {gw.keys.base}: {url} ({len(gw.tiles)} tiles so far)")
        try:
            serve_until(stop, httpd)
        except RuntimeError as exc:  # its one part that can die: say so and exit non-zero
            print(f"parkingtwin: error: dashboard: {exc}", file=sys.stderr, flush=True)
            gw.close()
            return 1
        httpd.shutdown()
        gw.close()
    return 0


def _add_dashboard(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dashboard", help="the fleet dashboard: an HTTP gateway to the live service")
    p.add_argument("--port", type=int, default=8080, help="HTTP port (8080; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="HTTP address (127.0.0.1; 0.0.0.0 to share on the network)")
    _floor_flags(p)
    add_json_flag(p)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_dashboard)


def cmd_router(args: argparse.Namespace) -> int:
    """A zenoh router in a Python session (where zenohd is not installed): the deploy config, flags on top."""
    import json as _json

    import zenoh

    from .acl import per_robot
    from .session import config_from_args

    conf = config_from_args(args)
    if args.users:
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", _json.dumps(str(Path(args.users).resolve())))
    acl = _json.loads(conf.get_json("access_control"))
    if acl.get("enabled"):
        acl = per_robot(acl)
        conf.insert_json5("access_control", _json.dumps(acl))
    if args.print_acl:
        print(_json.dumps(acl, indent=2))
        return 0
    stop = _stop_on_signals()
    with zenoh.open(conf) as session:
        emit(args, {"event": "ready", "zid": str(session.zid())}, f"zenoh router {session.zid()} running")
        stop.wait()
    return 0


def _add_router(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="a zenoh router (Python session) for hosts without zenohd")
    p.add_argument("--users", help="user:password dictionary file (overrides the config's)")
    p.add_argument("--print-acl", action="store_true",
                   help="print the access_control block with one rule per robot (for zenohd's config) and exit")
    add_json_flag(p)
    add_zenoh_args(p, mode="router")
    p.set_defaults(func=cmd_router)


def _floor_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--site", default="demo", help="site name in the key space (demo)")
    p.add_argument("--floor", default="B1", help="floor name in the key space (B1)")


def _ros_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--keys", choices=["rmw_zenoh", "bridge"], default="rmw_zenoh",
                   help="ROS 2 key convention: rmw_zenoh (default) or zenoh-bridge-ros2dds (bridge)")
    p.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID, for rmw_zenoh keys (0)")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The service's subcommands on the ``parkingtwin`` parser."""
    for add in (_add_worker, _add_robot, _add_ros_robot, _add_ros_play, _add_watch, _add_dashboard, _add_view_tileset,
                _add_router, _add_assemble):
        add(sub)


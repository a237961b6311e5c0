"""The dashboard gateway: an HTTP server that is a zenoh client of the service.

It keeps the newest update of every tile (from a query at start, then the live updates), the workers' status and the
occupancy, and serves them to browsers: the page (``service/static``, no CDN: it works offline), ``/api/manifest``,
``/api/tiles/<i>_<j>.glb``, ``.png`` (a top-down image) and ``.coverage.png`` (the floor's texel states, coloured as
:data:`COVERAGE_RGB`: what the frames saw, what only grazing views saw, what is inferred, what is the map's drawing),
``/api/tiles/<i>_<j>/textures/<part>`` (the image of
one part of it, what a texture-only update changed), ``/api/occupancy``, ``/api/trajectories`` (where
each robot has been, asked of the workers), ``/api/floor.glb`` (the whole floor
assembled from the tile GLBs), and ``/api/events``, a server-sent-event stream of tile updates, status (with the
robots' poses) and occupancy changes. A tile asked for before it exists is a 404 with a JSON reason.
"""

from __future__ import annotations

import io
import json
import queue
import re
import socket
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import msgpack
import numpy as np
import trimesh
import zenoh

from parkingtwin.texels import TexelState
from parkingtwin.tiles.glb_bytes import STATE_SUFFIX, image_mime, part_images, part_states, with_view_targets
from parkingtwin.web import web_module

from .keys import EVERY_WORKER, Keys
from .messages import Rejected, decode_tile, patched_update, update_refusal
from .writers import live_workers

__all__ = ["Gateway", "glb_topdown", "serve", "serve_until"]

STATIC = Path(__file__).resolve().parent / "static"
_IMPORTS = (
    '<script type="importmap">{"imports": {"three": "/vendor/three/build/three.module.js", '
    '"three/addons/": "/vendor/three/examples/jsm/"}}</script>\n<script type="module" src="/view3d.js"></script>'
)


def three_dir() -> Path | None:
    """three.js as install.sh puts it (npm, into .venv/share/parkingtwin-web), or under $PARKINGTWIN_WEB."""
    return web_module("three", "build/three.module.js")


def index_html() -> bytes:
    """The page, with the 3D view when three.js is installed (else a note saying how to get it)."""
    html = (STATIC / "index.html").read_text()
    if three_dir() is not None:
        return html.replace("<!-- VIEW3D -->", _IMPORTS).encode()
    return html.replace("<!-- 3D -->", "3D view: install three.js with ./install.sh (needs npm)").encode()
_TILE = re.compile(r"^/api/tiles/(-?\d{1,6}_-?\d{1,6})\.(glb|png|coverage\.png)$")
_TEXTURE = re.compile(r"^/api/tiles/(-?\d{1,6}_-?\d{1,6})/textures/([A-Za-z0-9._-]{1,64})$")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css"}


# the coverage view's colours by TexelState (the legend in static/style.css shows the same; none is an occupancy colour)
COVERAGE_RGB = np.zeros((256, 3), np.uint8)
COVERAGE_RGB[[TexelState.PRIOR, TexelState.OBSERVED, TexelState.FALLBACK, TexelState.INFERRED]] = [
    (58, 62, 70), (40, 170, 210), (230, 160, 40), (150, 100, 235)]


def _floor_top(g: trimesh.Trimesh, states: dict[str, np.ndarray], name: str, size: int, coverage: bool) -> np.ndarray:
    """(size, size, 3) uint8 of a floor part: its texture, or (``coverage``) its texel states coloured."""
    if not coverage:
        return np.asarray(g.visual.material.baseColorTexture.convert("RGB").resize((size, size)))
    st = states.get(name)
    if st is None:  # a GLB without texel states (an older one): all the prior's
        return np.broadcast_to(COVERAGE_RGB[TexelState.PRIOR], (size, size, 3))
    return COVERAGE_RGB[cv2.resize(st, (size, size), interpolation=cv2.INTER_NEAREST)]


def glb_topdown(glb: bytes, bounds: list[float], size: int = 256, coverage: bool = False) -> bytes:
    """A tile seen from above as RGBA PNG: its floor texture (or, ``coverage``, its texel states as
    :data:`COVERAGE_RGB`) where there is floor, structure dark, transparent beyond the lot."""
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    states = part_states(glb) if coverage else {}
    x0, y0, x1, y1 = bounds
    img = np.zeros((size, size, 3), np.uint8)
    alpha = np.zeros((size, size), np.uint8)

    def px(v: np.ndarray) -> np.ndarray:  # glTF y-up (x, z, -y) -> image pixels, row 0 at max y
        return np.column_stack([(v[:, 0] - x0) / (x1 - x0) * size, (y1 - (-v[:, 2])) / (y1 - y0) * size]) * 16

    for name, g in scene.geometry.items():
        tris = [t.round().astype(np.int32) for t in px(g.vertices)[g.faces]]
        if name.endswith("_floor"):
            tex = _floor_top(g, states, name, size, coverage)
            mask = np.zeros((size, size), np.uint8)
            cv2.fillPoly(mask, tris, 255, cv2.LINE_8, 4)
            img[mask > 0] = tex[mask > 0]
            alpha |= mask
        elif name.endswith("_structure"):  # the tops of walls and columns; not the slab under the floor
            tops = [t for t, k in zip(tris, g.vertices[g.faces][:, :, 1].min(1) > 0.5, strict=False) if k]
            cv2.fillPoly(img, tops, (70, 70, 80), cv2.LINE_8, 4)
            cv2.fillPoly(alpha, tops, 255, cv2.LINE_8, 4)
    ok, png = cv2.imencode(".png", np.dstack([img[:, :, ::-1], alpha]))
    return png.tobytes()


class Gateway:
    """The zenoh side: the newest tile updates, status, occupancy; fans events out to SSE clients."""

    def __init__(self, session: zenoh.Session, keys: Keys, max_clients: int = 64) -> None:
        self.session, self.keys = session, keys
        self.lock = threading.Lock()
        self.tiles: dict[str, dict] = {}
        self.owners: dict[str, dict] = {}  # tiles removed by a tombstone: who removed them, at which version
        self.pngs: dict[tuple[str, bool], tuple[int, bytes]] = {}  # (tile, coverage) -> (version, PNG)
        self.status: dict[str, dict] = {}
        self.manifest: dict = {}
        self.occupancy: dict = {}
        self.clients: list[queue.Queue] = []
        self.max_clients = max_clients
        self.rejects = 0
        self._asking: set[str] = set()  # tiles asked of their worker after a missed update
        self.alive = live_workers(session, keys)  # a tile whose writer is gone is taken from its new owner
        self._subs: list = []

    def start(self, timeout_s: float = 5.0) -> "Gateway":
        s, k = self.session, self.keys
        self._subs = [s.declare_subscriber(k.tile("*"), self._on_tile),
                      s.declare_subscriber(k.status("*"), self._on_status),
                      s.declare_subscriber(k.occupancy, self._on_occupancy)]
        for r in s.get(k.tile("*"), timeout=timeout_s, **EVERY_WORKER):
            if r.ok is not None:
                self._on_tile(r.ok)
        self.refresh(timeout_s)
        return self

    def refresh(self, timeout_s: float = 5.0) -> None:
        """Ask the workers for the manifest, the occupancy snapshot and their status (late joiner)."""
        for key, handle in ((self.keys.manifest, self._set_manifest), (self.keys.occupancy, self._set_occupancy),
                            (self.keys.status("*"), self._on_status)):
            for r in self.session.get(key, timeout=timeout_s, **EVERY_WORKER):
                if r.ok is not None:
                    handle(r.ok)

    def _unpack(self, sample: zenoh.Sample) -> dict | None:
        try:
            obj = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            return obj if isinstance(obj, dict) else None
        except Exception:  # a peer's garbage must not reach the browsers
            self.rejects += 1
            return None

    def _set_manifest(self, sample: zenoh.Sample) -> None:
        """A worker's manifest; the workers sharing a floor (``--shard``) each list their own tiles: merged."""
        m = self._unpack(sample)
        if m and isinstance(m.get("tiles"), dict):
            with self.lock:
                tiles = self.manifest.get("tiles", {}) if self.manifest.get("floor") == m.get("floor") else {}
                self.manifest = {**m, "tiles": {**tiles, **m["tiles"]}}

    def _set_occupancy(self, sample: zenoh.Sample) -> None:
        m = self._unpack(sample)
        if m and m.get("kind") == "snapshot":
            with self.lock:
                self.occupancy = m

    def _on_tile(self, sample: zenoh.Sample) -> None:
        try:
            u = decode_tile(sample.payload.to_bytes(), str(sample.key_expr))
        except Rejected:
            self.rejects += 1
            return
        key = u["tile"]
        if not re.fullmatch(r"-?\d{1,6}_-?\d{1,6}", key):
            self.rejects += 1
            return
        with self.lock:
            refused = update_refusal(self.tiles.get(key) or self.owners.get(key), u, self.alive)
            if refused is not None:
                self.rejects += refused != "stale"
                return
            whole = patched_update(self.tiles.get(key), u)
            if whole is None:
                pass  # a texture update of a version this gateway missed: the whole tile is asked for, below
            elif u["removed"]:
                self.tiles.pop(key, None)
                self.owners[key] = {"worker": u.get("worker", ""), "version": u["version"]}
            else:
                self.tiles[key] = whole
        if whole is None:
            return self._ask_tile(key)
        # a texture-only update says which parts' images changed: a 3D view holding the version it patches swaps
        # those images and keeps the mesh
        self.broadcast("tile", {"tile": key, "version": u["version"], "frames": u.get("frames", 0),
                                "bounds": u.get("bounds"), "removed": u["removed"],
                                # the images a view swaps (the texel states ride along in the GLB it keeps)
                                "textures": sorted(n for n in u["textures"] if not n.endswith(STATE_SUFFIX))
                                if "textures" in u else None,
                                "base": u.get("base")})

    def _ask_tile(self, key: str) -> None:
        """The whole tile from its worker, in a thread of its own (this is a zenoh callback)."""
        with self.lock:
            if key in self._asking:
                return
            self._asking.add(key)

        def ask() -> None:
            try:
                for r in self.session.get(self.keys.tile(key), timeout=5):
                    if r.ok is not None:
                        self._on_tile(r.ok)
            finally:
                with self.lock:
                    self._asking.discard(key)

        threading.Thread(target=ask, name=f"ask-{key}", daemon=True).start()

    def _on_status(self, sample: zenoh.Sample) -> None:
        m = self._unpack(sample)
        if m and isinstance(m.get("worker"), str):
            with self.lock:
                self.status[m["worker"]] = m
            self.broadcast("status", m)

    def _on_occupancy(self, sample: zenoh.Sample) -> None:
        m = self._unpack(sample)
        if not m or m.get("kind") != "changes":
            return
        with self.lock:
            spaces = self.occupancy.get("spaces")
            for c in m.get("changes", []):
                if spaces is not None and c.get("space") in spaces:
                    spaces[c["space"]].update(state=c.get("to"), last_change_ns=c.get("stamp_ns"))
            if self.occupancy:
                self.occupancy["counts"] = m.get("counts", self.occupancy.get("counts"))
        self.broadcast("occupancy", {"changes": m.get("changes", []), "counts": m.get("counts")})

    # -- browsers ------------------------------------------------------------------------------------------------
    def broadcast(self, event: str, data: dict) -> None:
        text = f"event: {event}\ndata: {json.dumps(data, default=str)}\n\n".encode()
        with self.lock:
            clients = list(self.clients)
        for q in clients:
            try:
                q.put_nowait(text)
            except queue.Full:  # a client that does not read is cut off, not waited for
                self.drop_client(q)

    def add_client(self, address: str = "") -> queue.Queue | None:
        """A new event stream's queue; None when ``max_clients`` streams are open, or a quarter of them from
        ``address`` (one client cannot take them all)."""
        with self.lock:
            mine = sum(1 for q in self.clients if getattr(q, "address", None) == address)
            if len(self.clients) >= self.max_clients or mine >= max(1, self.max_clients // 4):
                return None
            q: queue.Queue = queue.Queue(maxsize=256)
            q.address = address
            self.clients.append(q)
            return q

    def drop_client(self, q: queue.Queue) -> None:
        with self.lock:
            if q in self.clients:
                self.clients.remove(q)

    def manifest_json(self) -> dict:
        with self.lock:
            m = dict(self.manifest)
            tiles = {k: dict(v) for k, v in m.get("tiles", {}).items()}
            for k, u in self.tiles.items():  # an update is newer than the manifest the gateway started with
                e = tiles.setdefault(k, {"bounds": u.get("bounds")})
                e.update(baked=u["version"], frames=u.get("frames", 0),
                         version=max(int(e.get("version") or 0), int(u["version"])))
            workers = {w: {x: s.get(x) for x in ("fps", "frames_fused", "queue", "drops", "rejects")}
                       for w, s in self.status.items()}
        return {"site": self.keys.site, "floor": self.keys.floor, "grid": m.get("grid"),
                "world_from_map": m.get("world_from_map"), "tiles": tiles, "live": sorted(self.tiles),
                "workers": workers}

    def trajectories_json(self, timeout_s: float = 2.0) -> dict:
        """Each robot's trail as the workers keep it (asked now; of workers sharing a floor, the longest trail of
        each robot): ``{robot: {"x": [...], "y": [...], "yaw_deg": [...], "stamp_ns": [...]}}``."""
        robots: dict[str, dict] = {}
        for r in self.session.get(self.keys.trajectories, timeout=timeout_s, **EVERY_WORKER):
            m = self._unpack(r.ok) if r.ok is not None else None
            for robot, trail in ((m or {}).get("robots") or {}).items():
                if isinstance(trail, dict) and len(trail.get("x", [])) > len(robots.get(robot, {}).get("x", [])):
                    robots[str(robot)[:64]] = {k: list(trail.get(k, []))
                                               for k in ("x", "y", "yaw_deg", "stamp_ns")}
        return {"site": self.keys.site, "floor": self.keys.floor, "robots": robots}

    def tile_glb(self, key: str) -> bytes | None:
        with self.lock:
            u = self.tiles.get(key)
        return u["glb"] if u else None

    def tile_texture(self, key: str, part: str) -> bytes | None:
        """The image of one part of the tile's newest GLB (JPEG or PNG bytes), or None."""
        glb = self.tile_glb(key)
        return part_images(glb).get(part) if glb else None

    def tile_png(self, key: str, coverage: bool = False) -> bytes | None:
        """The tile's top-down PNG (:func:`glb_topdown`) of its newest version, or None."""
        with self.lock:
            u = self.tiles.get(key)
            cached = self.pngs.get((key, coverage))
        if u is None:
            return None
        if cached and cached[0] == u["version"]:
            return cached[1]
        png = glb_topdown(u["glb"], u["bounds"], coverage=coverage)
        with self.lock:
            self.pngs[(key, coverage)] = (u["version"], png)
        return png

    def floor_glb(self) -> bytes | None:
        """All live tiles in one GLB (each tile's nodes as they are; tiles share world coordinates)."""
        with self.lock:
            glbs = [u["glb"] for _, u in sorted(self.tiles.items())]
        if not glbs:
            return None
        scene = trimesh.Scene()
        for b in glbs:
            scene.add_geometry(trimesh.load(io.BytesIO(b), file_type="glb"))
        return with_view_targets(scene.export(file_type="glb"))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []
        self.alive.close()


class _Handler(BaseHTTPRequestHandler):
    """The dashboard's HTTP routes (``ROUTES``: exact paths; tiles and three.js by prefix) over the gateway ``gw``."""

    server_version = "parkingtwin-dashboard"
    gw: Gateway
    ROUTES = {"/": "_page", "/index.html": "_page", "/app.js": "_static", "/style.css": "_static",
              "/view3d.js": "_static", "/api/manifest": "_manifest", "/api/occupancy": "_occupancy",
              "/api/trajectories": "_trajectories",
              "/api/floor.glb": "_floor", "/api/events": "_events"}

    header_deadline_s = 5.0  # the request line and headers must arrive within this (slowloris)

    def log_message(self, *args) -> None:  # quiet: the terminal shows the demo's progress
        pass

    def handle_one_request(self) -> None:
        self._deadline = threading.Timer(self.header_deadline_s, self._cut)
        self._deadline.daemon = True
        self._deadline.start()
        try:
            super().handle_one_request()
        finally:
            self._deadline.cancel()

    def parse_request(self) -> bool:
        ok = super().parse_request()
        self._deadline.cancel()  # the headers are in (the routes read no body)
        return ok

    def _cut(self) -> None:
        """A client too slow with its request: its socket is shut, which ends the read it is holding."""
        try:
            self.request.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def _send(self, code: int, body: bytes, ctype: str, cache: bool = False, name: str | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        if name:
            self.send_header("Content-Disposition", f'attachment; filename="{name}"')
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj: dict, code: int = 200) -> None:
        self._send(code, json.dumps(obj).encode(), "application/json")

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        path = self.path.split("?", 1)[0]
        try:
            if path in self.ROUTES:
                return getattr(self, self.ROUTES[path])(path)
            if path.startswith("/vendor/three/"):
                return self._vendor(path[len("/vendor/three/"):])
            m = _TILE.match(path)
            if m:
                return self._tile(*m.groups())
            m = _TEXTURE.match(path)
            if m:
                return self._texture(*m.groups())
            return self._json({"error": "not found", "path": path[:200]}, 404)
        except (BrokenPipeError, ConnectionResetError):
            return None

    def _page(self, path: str) -> None:
        self._send(200, index_html(), _TYPES[".html"])

    def _static(self, path: str) -> None:
        f = STATIC / path.lstrip("/")
        self._send(200, f.read_bytes(), _TYPES[f.suffix])

    def _manifest(self, path: str) -> None:
        self._json(self.gw.manifest_json())

    def _occupancy(self, path: str) -> None:
        with self.gw.lock:
            occ = self.gw.occupancy
        if not occ:  # not an error: no worker has published occupancy yet
            return self._send(204, b"", "application/json")
        return self._json(occ)

    def _trajectories(self, path: str) -> None:
        self._json(self.gw.trajectories_json())

    def _floor(self, path: str) -> None:
        body = self.gw.floor_glb()
        if body is None:
            return self._json({"error": "no tile has been published yet"}, 404)
        return self._send(200, body, "model/gltf-binary", name=f"{self.gw.keys.site}-{self.gw.keys.floor}.glb")

    def _tile(self, key: str, kind: str) -> None:
        body = self.gw.tile_glb(key) if kind == "glb" else self.gw.tile_png(key, coverage=kind == "coverage.png")
        if body is None:
            return self._json({"error": "no such tile, or not baked yet", "tile": key}, 404)
        return self._send(200, body, "model/gltf-binary" if kind == "glb" else "image/png")

    def _texture(self, key: str, part: str) -> None:
        body = self.gw.tile_texture(key, part)
        if body is None:
            return self._json({"error": "no such tile or textured part", "tile": key, "part": part}, 404)
        return self._send(200, body, image_mime(body) or "application/octet-stream")

    def _vendor(self, rel: str) -> None:
        root = three_dir()
        f = (root / rel).resolve() if root else None
        if f is None or not f.is_file() or f.suffix != ".js" or root not in f.parents:
            return self._json({"error": "not found", "path": rel[:200]}, 404)
        return self._send(200, f.read_bytes(), _TYPES[".js"], cache=True)

    def _events(self, path: str) -> None:
        q = self.gw.add_client(self.client_address[0])
        if q is None:
            return self._json({"error": "too many event streams"}, HTTPStatus.SERVICE_UNAVAILABLE)
        self.server.release(self.request)  # a stream is bounded by the streams' limit, not the requests' slots
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(b"retry: 1000\n\n")
            self.wfile.flush()
            while True:
                try:
                    self.wfile.write(q.get(timeout=10))
                except queue.Empty:
                    self.wfile.write(b": keep-alive\n\n")  # also finds clients that went away
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass
        finally:
            self.gw.drop_client(q)
        return None


def _handler(gw: Gateway) -> type[_Handler]:
    return type("Handler", (_Handler,), {"gw": gw})


class _BoundedServer(ThreadingHTTPServer):
    """A thread per connection, at most ``max_connections`` of them answering requests; one more is answered 503
    and closed. An event stream gives its slot back (:meth:`release`): streams have their own limit."""

    daemon_threads = True
    request_queue_size = 512  # the listen backlog (socketserver's 5 leaves a burst of clients unaccepted)

    def __init__(self, address: tuple[str, int], handler: type, max_connections: int) -> None:
        super().__init__(address, handler)
        self._slots = threading.BoundedSemaphore(max_connections)
        self._holding: set = set()
        self._held = threading.Lock()

    def release(self, request) -> None:
        """``request``'s slot back, once."""
        with self._held:
            if request not in self._holding:
                return
            self._holding.discard(request)
        self._slots.release()

    def process_request(self, request, client_address) -> None:
        if not self._slots.acquire(blocking=False):
            try:
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        with self._held:
            self._holding.add(request)
        try:
            super().process_request(request, client_address)
        except Exception:  # no thread started: give the slot back
            self.release(request)
            raise

    def process_request_thread(self, request, client_address) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.release(request)


def serve(gw: Gateway, host: str = "127.0.0.1", port: int = 8080, idle_timeout_s: float = 15.0,
          max_connections: int = 512, header_deadline_s: float = 5.0) -> ThreadingHTTPServer:
    """Start the HTTP server in a daemon thread; returns it (``shutdown()`` to stop).

    A connection that sends nothing (or stops reading) for ``idle_timeout_s`` is closed, one whose request line and
    headers take longer than ``header_deadline_s`` (a header line now and then) too, and at most
    ``max_connections`` requests are answered at once; event streams are bounded apart (the gateway's
    ``max_clients``, a quarter of them per client address): idle, slow or streaming sockets cannot hold the
    threads that answer the others."""
    handler = _handler(gw)
    handler.timeout = idle_timeout_s  # StreamRequestHandler applies it to the socket
    handler.header_deadline_s = header_deadline_s
    httpd = _BoundedServer((host, port), handler, max_connections)
    httpd.thread = threading.Thread(target=httpd.serve_forever, name="dashboard", daemon=True)
    httpd.thread.start()
    return httpd


def serve_until(stop: threading.Event, httpd: ThreadingHTTPServer, check_s: float = 0.5) -> None:
    """Wait for ``stop``; RuntimeError as soon as the HTTP thread has died (the dashboard must not look alive
    when it no longer serves)."""
    while not stop.wait(check_s):
        if not httpd.thread.is_alive():
            raise RuntimeError(f"the HTTP server on port {httpd.server_address[1]} stopped serving")

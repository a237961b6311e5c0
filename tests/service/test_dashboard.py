"""The dashboard: the gateway (a `parkingtwin dashboard` process, a zenoh client of an in-process worker) over HTTP,
and the page in a real headless Chromium (Debian's, driven by Playwright)."""

from __future__ import annotations

import io
import json
import shutil
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
import zenoh
from svc_helpers import start, wait_ready, worker_in_process

from parkingtwin.datasets import IcparkDataset
from parkingtwin.service.dashboard import COVERAGE_RGB
from parkingtwin.service.keys import Keys
from parkingtwin.service.messages import FrameHeader, encode_frame
from parkingtwin.service.worker import Worker
from parkingtwin.texels import TexelState

KEYS = Keys("demo", "B1")
ARTEFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


class Feed:
    """Frames of the tiny dataset put on the worker's frame key, as a robot would."""

    def __init__(self, session: zenoh.Session, worker: Worker, ds_path: Path) -> None:
        self.session, self.worker, self.ds = session, worker, IcparkDataset(ds_path)

    def send(self, frames: range, robot: str = "r1") -> None:
        r0 = self.worker.stats.received
        for i in frames:
            f = self.ds.frame(i)
            msg = encode_frame(FrameHeader("demo", "B1", robot, i), f.T_wc, self.ds.K, f.rgb,
                               (f.depth * 1000).astype(np.uint16))
            self.session.put(KEYS.frames(robot), msg, congestion_control=zenoh.CongestionControl.BLOCK)
        end = time.monotonic() + 120
        while time.monotonic() < end and (self.worker.stats.received < r0 + len(frames) or not self.worker.inbox.empty()
                                          or self.worker.cache.dirty or self.worker.pending):
            time.sleep(0.1)
        assert self.worker.wait_baked(120)


@pytest.fixture(scope="module")
def service(_tiny_store, tiny_ds, tmp_path_factory):
    path = tmp_path_factory.mktemp("dash") / "twin.zarr"
    shutil.copytree(_tiny_store, path)
    with worker_in_process(path, status_every_s=0.3) as (worker, cs, ep):
        feed = Feed(cs, worker, tiny_ds)
        feed.send(range(0, 12))
        gateway = start("dashboard", "--port", "0", "--connect", ep, "--json")
        url = wait_ready(gateway)["url"]
        yield url, worker, feed
        gateway.terminate()
        gateway.wait(10)


def get(url: str) -> tuple[int, bytes, str]:
    try:
        with urllib.request.urlopen(url, timeout=20) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers.get("Content-Type", "")


def baked(worker: Worker) -> dict[str, int]:
    return {k: e["baked"] for k, e in worker.manifest.items() if e["baked"]}


def test_gateway_serves_tiles_and_clear_404s(service):
    url, worker, _ = service
    code, body, _ = get(url + "api/manifest")
    m = json.loads(body)
    # every tile: the baked ones and the map's prior of those no frame reached (version 0)
    assert code == 200 and set(m["live"]) == set(worker.manifest) and m["grid"]["size_m"] == 16.0
    assert {k for k, e in m["tiles"].items() if e.get("baked")} == set(baked(worker))
    key = sorted(baked(worker))[0]
    code, body, ctype = get(url + f"api/tiles/{key}.glb")
    assert code == 200 and body[:4] == b"glTF" and ctype == "model/gltf-binary"
    code, body, ctype = get(url + f"api/tiles/{key}.png")
    assert code == 200 and body[:8] == b"\x89PNG\r\n\x1a\n"
    # the coverage view: the floor's texel states in the dashboard's colours, the seen ones where frames were fused
    code, body, ctype = get(url + f"api/tiles/{key}.coverage.png")
    assert code == 200 and ctype == "image/png"
    cov = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1].reshape(-1, 3)
    colours = {tuple(c) for c in np.unique(cov, axis=0)}
    assert colours & {tuple(COVERAGE_RGB[TexelState.OBSERVED]), tuple(COVERAGE_RGB[TexelState.FALLBACK])}
    assert colours <= {tuple(c) for c in COVERAGE_RGB[:4]} | {(0, 0, 0), (70, 70, 80)}  # states, outside, structure
    code, body, ctype = get(url + f"api/tiles/{key}/textures/{key}_floor")  # what a texture-only update changes
    assert code == 200 and ctype in ("image/jpeg", "image/png") and body[:2] in (b"\xff\xd8", b"\x89P")
    for missing in ("api/tiles/40_40.glb", "api/tiles/40_40.png", "api/tiles/../../etc.glb", "api/nothing",
                    f"api/tiles/{key}/textures/{key}_roof", "api/tiles/40_40/textures/40_40_floor"):
        code, body, ctype = get(url + missing)
        assert code == 404 and ctype == "application/json" and "error" in json.loads(body), missing
    code, body, _ = get(url + "api/floor.glb")
    assert code == 200 and body[:4] == b"glTF"
    faces = sum(len(g.faces) for g in trimesh.load(io.BytesIO(body), file_type="glb").geometry.values())
    assert faces == sum(len(worker.store.mesh(t).faces) for t in worker.store.tiles)  # the whole floor
    code, body, _ = get(url + "api/occupancy")
    assert code == 200 and json.loads(body)["kind"] == "snapshot"
    # where the robot has been, as the worker keeps it
    code, body, _ = get(url + "api/trajectories")
    kept = worker.trajectories.message("demo", "B1", "worker")["robots"]["r1"]
    assert code == 200 and json.loads(body)["robots"]["r1"]["x"] == kept["x"] and len(kept["x"]) >= 2


def test_gateway_survives_clients_that_leave_mid_stream(service):
    url, _, feed = service
    host, port = url.split("//")[1].rstrip("/").split(":")
    for _ in range(5):  # event streams dropped after a few bytes, while updates are being pushed
        s = socket.create_connection((host, int(port)), timeout=10)
        s.sendall(b"GET /api/events HTTP/1.1\r\nHost: x\r\n\r\n")
        assert b"text/event-stream" in s.recv(4096)
        s.close()
    feed.send(range(12, 15))
    code, body, _ = get(url + "api/manifest")
    m = json.loads(body)
    assert code == 200 and m["live"] and m["world_from_map"] == worker_manifest(feed)["world_from_map"]
    # each tile's version follows its updates, not the manifest the gateway started with
    for k, e in m["tiles"].items():
        if e.get("baked"):
            assert e["version"] >= e["baked"], (k, e)


def worker_manifest(feed) -> dict:
    return feed.worker.manifest_message()


def test_page_in_chromium_shows_tiles_and_redraws_an_update(service):
    from playwright.sync_api import sync_playwright

    assert CHROMIUM, "Debian's chromium is needed (./install.sh installs it)"
    url, worker, feed = service
    errors = []
    ARTEFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM, args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
        )
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        n = len(baked(worker))
        page.wait_for_function(f"document.getElementById('tiles-count').textContent === '{n} tiles'", timeout=20000)
        page.wait_for_function("Object.keys(window.dashboard.redraws).length > 0", timeout=20000)
        assert page.locator("#tile-list tr").count() == n
        # opened after the robot drove: its trail is there from the start, not only from the status that follows
        kept = len(worker.trajectories.message("demo", "B1", "worker")["robots"]["r1"]["x"])
        assert kept >= 2 and page.evaluate("window.dashboard.robots.r1.trail.length") >= kept
        # push a tile update while the page is open: more frames, a new version of the tiles they see
        before = baked(worker)
        redraws = page.evaluate("({...window.dashboard.redraws})")
        feed.send(range(15, 22), robot="r2")
        changed = {k: v for k, v in baked(worker).items() if v > before.get(k, 0)}
        assert changed
        key, version = sorted(changed.items())[0]
        page.wait_for_function(f"(window.dashboard.tiles['{key}'] || {{}}).version === {version}", timeout=20000)
        page.wait_for_function(f"(window.dashboard.redraws['{key}'] || 0) > {redraws.get(key, 0)}", timeout=20000)
        assert page.locator(f"#tile-list tr[data-tile='{key}'] td").nth(1).inner_text() == str(version)
        page.wait_for_function("Object.keys(window.dashboard.robots).length > 0", timeout=20000)
        # the 3D view (three.js from npm, served by the gateway) has the updated tile too
        page.wait_for_function(f"(window.dashboard.loaded3d || {{}})['{key}'] === {version}", timeout=30000)
        # the worker sent those updates as the changed images alone, and the 3D view swapped them into the mesh it had
        page.wait_for_function("(window.dashboard.retextured || 0) > 0", timeout=30000)
        shot = ARTEFACTS / "dashboard.png"
        page.screenshot(path=str(shot), full_page=True)
        # the coverage view: every tile's image again, of its texel states, and the legend that reads them
        redraws = page.evaluate("({...window.dashboard.redraws})")
        page.check("#coverage")
        page.wait_for_function(f"(window.dashboard.redraws['{key}'] || 0) > {redraws.get(key, 0)}", timeout=20000)
        assert page.locator("#coverage-legend").is_visible()
        assert page.evaluate(f"window.dashboard.images['{key}'].src").split("?")[0].endswith(".coverage.png")
        page.screenshot(path=str(ARTEFACTS / "dashboard-coverage.png"), full_page=True)
        page.uncheck("#coverage")
        # the whole floor as the assemble job writes it, shown in the same view in the tiles' place
        import trimesh

        from parkingtwin.tiles.build import export_store

        floor = ARTEFACTS / "dashboard-floor.glb"
        export_store(worker.store, floor)
        expected = sum(len(g.faces) for g in trimesh.load(floor, force="scene").geometry.values())
        body = floor.read_bytes()
        page.route("**/assembled.glb", lambda route: route.fulfill(body=body, content_type="model/gltf-binary"))
        assert page.evaluate("url => window.dashboard.showFloor(url)", url + "assembled.glb") == expected
        assert page.evaluate("Object.keys(window.dashboard.loaded3d).length") > 0
        browser.close()
    assert errors == []
    img = cv2.imread(str(shot))
    assert img is not None and img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 200


def test_idle_connections_are_closed_and_bounded():
    import select
    import socket
    import urllib.request

    from parkingtwin.service.dashboard import serve
    from parkingtwin.service.session import free_port

    port = free_port()
    httpd = serve(None, "127.0.0.1", port, idle_timeout_s=2.0, max_connections=8)
    try:
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(30)]  # connect, send nothing
        answered: dict[socket.socket, bytes] = {}
        end = time.monotonic() + 1.0  # well inside the idle timeout
        while time.monotonic() < end:
            ready, _, _ = select.select([s for s in idle if s not in answered], [], [], 0.1)
            for s in ready:
                answered[s] = s.recv(4096)
        assert len(answered) == 30 - 8 and all(a.startswith(b"HTTP/1.1 503") for a in answered.values())
        held = [s for s in idle if s not in answered]  # these hold the 8 threads, saying nothing
        ready, _, _ = select.select(held, [], [], 4.0)
        time.sleep(0.5)
        ready, _, _ = select.select(held, [], [], 0.1)
        assert len(ready) == 8 and all(s.recv(4096) == b"" for s in ready)  # closed by the server after 2 s
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5) as r:  # and it still serves
            assert r.status == 200
        for s in idle:
            s.close()
    finally:
        httpd.shutdown()


def test_a_dead_http_thread_ends_the_dashboard():
    """The dashboard's wait notices its HTTP thread ending (here: its serve loop shut down under it) at once."""
    import threading

    from parkingtwin.service.dashboard import Gateway, serve, serve_until
    from parkingtwin.service.session import zenoh_config

    with zenoh.open(zenoh_config("peer")) as s:
        gw = Gateway(s, Keys("demo", "B1"))
        httpd = serve(gw, "127.0.0.1", 0)
        httpd.shutdown()  # the serve loop returns: the thread ends
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match="stopped serving"):
            serve_until(threading.Event(), httpd, check_s=0.1)
        assert time.monotonic() - t0 < 10
        httpd.server_close()


def test_the_manifests_of_a_floors_workers_are_merged():
    """Workers sharing a floor (``--shard``) each answer the manifest with their own tiles: the gateway holds all."""
    import msgpack

    from parkingtwin.service.dashboard import Gateway
    from parkingtwin.service.session import free_port, zenoh_config

    keys, ep = Keys("demo", "B1"), f"tcp/127.0.0.1:{free_port()}"

    def answer(tiles):
        body = msgpack.packb({"site": "demo", "floor": "B1", "grid": {"size_m": 16.0, "ni": 2, "nj": 1},
                              "tiles": {k: {"version": 1, "frames": 3, "baked": 1, "bounds": [0, 0, 1, 1]}
                                        for k in tiles}})
        return lambda q: q.reply(keys.manifest, body)

    with (zenoh.open(zenoh_config("peer", listen=[ep])) as a, zenoh.open(zenoh_config("peer", [ep])) as b,
          zenoh.open(zenoh_config("peer", [ep])) as c):
        qa = a.declare_queryable(keys.manifest, answer(["0_0"]))
        qb = b.declare_queryable(keys.manifest, answer(["1_0"]))
        time.sleep(0.5)
        gw = Gateway(c, keys)
        gw.refresh(timeout_s=2)
        assert set(gw.manifest_json()["tiles"]) == {"0_0", "1_0"}
        qa.undeclare()
        qb.undeclare()


def test_under_a_flood_of_streams_and_slow_requests_ordinary_requests_are_served():
    """200 hostile connections at once: 64 event streams (before, they held every request slot and the dashboard
    answered every other client 503), 70 slowloris requests that send a header line every second (before, never
    timed out), 66 that connect and say nothing. 100 ordinary requests meanwhile: at least 95 answered within 1 s
    each; the slow ones cut at the header deadline; streams bounded per client address."""
    import threading

    from parkingtwin.service.dashboard import Gateway, serve
    from parkingtwin.service.session import free_port, zenoh_config

    with zenoh.open(zenoh_config("peer")) as session:
        gw = Gateway(session, Keys("demo", "B1"), max_clients=64)
        port = free_port()
        httpd = serve(gw, "127.0.0.1", port, header_deadline_s=3.0)
        stop, hostile = threading.Event(), []
        try:
            for _ in range(64):
                s = socket.create_connection(("127.0.0.1", port))
                s.sendall(b"GET /api/events HTTP/1.1\r\nHost: x\r\n\r\n")
                hostile.append(s)
            slow = [socket.create_connection(("127.0.0.1", port)) for _ in range(70)]
            hostile += slow + [socket.create_connection(("127.0.0.1", port)) for _ in range(66)]

            def trickle() -> None:
                for s in slow:
                    s.sendall(b"GET / HTTP/1.1\r\n")
                while not stop.wait(1.0):
                    for s in slow:
                        try:
                            s.sendall(b"X-Slow: 1\r\n")
                        except OSError:
                            pass

            threading.Thread(target=trickle, daemon=True).start()
            time.sleep(0.5)
            streams = [s.recv(64) for s in hostile[:64]]
            assert sum(r.startswith(b"HTTP/1.0 200") for r in streams) == 16  # a quarter of the streams per address
            assert sum(b" 503 " in r for r in streams) == 48
            served = 0
            for _ in range(100):
                t0 = time.monotonic()
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/manifest", timeout=1.0) as r:
                        served += r.status == 200 and time.monotonic() - t0 <= 1.0
                except OSError:
                    pass
            assert served >= 95, served
            time.sleep(3.5)  # past the header deadline: the slow requests are cut, though they kept talking
            for s in slow:
                s.settimeout(1.0)
            cut = sum(_closed(s) for s in slow)
            assert cut == 70, cut
        finally:
            stop.set()
            for s in hostile:
                s.close()
            httpd.shutdown()


def _closed(s: socket.socket) -> bool:
    """Whether the server closed ``s`` (what it sent before, e.g. nothing or an error page, read away)."""
    try:
        while True:
            data = s.recv(4096)
            if not data:
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except OSError:
        return False


def test_status_panel_follows_the_events_while_the_rest_loads(service):
    """The robots' trails never load (the request hangs): the status panel still shows the worker's figures from
    the event stream, updates are listed as they come, and the panel says when the worker goes silent."""
    from playwright.sync_api import sync_playwright

    url, worker, feed = service
    errors = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.on("pageerror", lambda e: errors.append(str(e)))
        hung = []
        page.route("**/api/trajectories", hung.append)  # neither answered nor failed, until continued below
        page.goto(url)
        page.wait_for_function("(document.getElementById('worker-state') || {}).textContent === "
                               f"'{worker.name}: normal'", timeout=20000)
        status = page.inner_text("#status")
        assert "frames/s" in status and f"{worker.stats.fused} fused" in status and "load " in status
        assert not page.evaluate("window.dashboard.ready")  # the manifest's part waits; the panel did not
        feed.send(range(22, 26), robot="r3")
        page.wait_for_function("window.dashboard.held.length > 0", timeout=20000)
        assert page.locator("#updates li").count() == 0  # held until the manifest's tiles are in: none lost
        hung[0].continue_()
        page.wait_for_function("window.dashboard.ready && window.dashboard.held.length === 0", timeout=20000)
        assert page.locator("#updates li").count() > 0 and page.evaluate("window.dashboard.updates") > 0
        assert page.evaluate("window.dashboard.robots.r3.trail.length") >= 1
        browser.close()
    assert errors == []


def test_tiles_are_transparent_beyond_the_lot(service):
    url, worker, _ = service
    key = sorted(baked(worker))[0]
    code, body, ctype = get(url + f"api/tiles/{key}.png")
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
    assert code == 200 and ctype == "image/png" and img.shape[2] == 4
    alpha = img[:, :, 3]
    assert (alpha == 255).mean() > 0.2  # floor and structure
    floor = img[alpha == 255][:, :3]
    assert floor.std() > 5  # the floor's texture, not one colour
    assert not (img[alpha == 0][:, :3] > 0).any()  # beyond the lot: nothing drawn

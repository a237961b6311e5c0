"""A CesiumJS viewer of a tileset directory: ``parkingtwin view-tileset DIR`` serves it on loopback.

``/`` is the viewer page (``static/tileset.html``), ``/cesium/`` CesiumJS as install.sh puts it (npm, into
``.venv/share/parkingtwin-web``), anything else a file under DIR (``tileset.json``, ``tiles/``, ``lod/``). The page
polls ``tileset.json``, so a directory that ``assemble --every --tileset DIR`` keeps up to date is followed live.
"""

from __future__ import annotations

import functools
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import urlsplit

from parkingtwin.web import web_module

__all__ = ["cesium_dir", "serve_tileset"]

PAGE = Path(__file__).resolve().parent / "static" / "tileset.html"


def cesium_dir() -> Path | None:
    """CesiumJS's ``Build/Cesium`` under $PARKINGTWIN_WEB or the venv's ``share/parkingtwin-web``, or None."""
    root = web_module("cesium", "Build/Cesium/Cesium.js")
    return root / "Build" / "Cesium" if root else None


class _Handler(SimpleHTTPRequestHandler):
    cesium: Path

    def translate_path(self, path: str) -> str:
        p = urlsplit(path).path
        if p in ("/", "/index.html"):
            return str(PAGE)
        if p.startswith("/cesium/"):
            return super().translate_path("/" + p[len("/cesium/"):]).replace(self.directory, str(self.cesium), 1)
        return super().translate_path(path)

    def end_headers(self) -> None:
        if urlsplit(self.path).path.endswith(".json"):
            self.send_header("Cache-Control", "no-store")  # the tree changes; node files carry their version
        super().end_headers()

    def log_message(self, *args) -> None:  # quiet: a viewer fetches hundreds of files
        pass


def serve_tileset(directory: str | Path, host: str = "127.0.0.1", port: int = 8090) -> ThreadingHTTPServer:
    """Serve ``directory`` and the viewer in a daemon thread; returns the server (``shutdown()`` to stop)."""
    cesium = cesium_dir()
    if cesium is None:
        raise FileNotFoundError("CesiumJS is not installed: run ./install.sh (it installs it with npm)")
    handler = type("TilesetHandler", (_Handler,), {"cesium": cesium})
    httpd = ThreadingHTTPServer((host, port), functools.partial(handler, directory=str(Path(directory).resolve())))
    httpd.thread = threading.Thread(target=httpd.serve_forever, name="tileset-viewer", daemon=True)
    httpd.thread.start()
    return httpd

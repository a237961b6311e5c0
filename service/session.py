"""Zenoh configuration from the usual flags (``--mode --connect --listen --config``), as in the zenoh examples."""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import time
from typing import Literal

import zenoh

from parkingtwin.errors import InputError

__all__ = ["add_zenoh_args", "config_from_args", "free_port", "undeclare_all", "wait_ready", "zenoh_config"]


ZenohMode = Literal["peer", "client", "router"]


def add_zenoh_args(p: argparse.ArgumentParser, mode: ZenohMode = "peer") -> None:
    """The zenoh flags of the examples: ``--mode --connect --listen --config`` (and ``--user --password``)."""
    p.add_argument("--mode", "-m", choices=["peer", "client", "router"], default=None,
                   help=f"zenoh session mode (default {mode}, or the config file's)")
    p.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--config", "-c", metavar="FILE", help="zenoh configuration file (JSON5)")
    p.add_argument("--scout", action="store_true",
                   help="find other sessions by UDP multicast on the local network (off unless given here or in "
                        "the config file: nothing leaves this machine unasked)")
    p.add_argument("--user", help="zenoh user name (where the routers authenticate)")
    p.add_argument("--password", help="zenoh password")
    p.set_defaults(zenoh_default_mode=mode)


def zenoh_config(mode: ZenohMode | None = None, connect: list[str] = (), listen: list[str] = (),
                 config: str | None = None, default_mode: ZenohMode = "peer", user: str | None = None,
                 password: str | None = None, scout: bool = False) -> zenoh.Config:
    """A zenoh Config: the file's (if any), then the flags on top. Multicast scouting (UDP to the local network) is
    off unless ``scout`` or the file turns it on, so that sessions meet where they are told to and nowhere else and
    nothing leaves the machine unasked (zenoh's own default is on). Without a file and without ``listen``, a peer or
    router listens on loopback only (zenoh's own default is every interface): listening beyond it takes an explicit
    ``--listen`` or a config file with the router's authentication."""
    try:
        conf = zenoh.Config.from_file(config) if config else zenoh.Config()
    except Exception as exc:  # zenoh raises ZError for missing or malformed files
        raise InputError(config, f"not a usable zenoh configuration ({exc})") from None
    if mode or not config:
        conf.insert_json5("mode", json.dumps(mode or default_mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif not config and (mode or default_mode) in ("peer", "router"):
        # zenoh's default is every interface, without authentication: without a config file, loopback only
        port = 7447 if (mode or default_mode) == "router" else 0
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    if scout:
        conf.insert_json5("scouting/multicast/enabled", "true")
    elif not config or connect or listen:  # (a file that turns it on, without endpoints on top, is obeyed)
        conf.insert_json5("scouting/multicast/enabled", "false")
    if user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password or ""))
    return conf


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The zenoh configuration the flags describe."""
    return zenoh_config(args.mode, args.connect, args.listen, args.config, getattr(args, "zenoh_default_mode", "peer"),
                        getattr(args, "user", None), getattr(args, "password", None), getattr(args, "scout", False))


def undeclare_all(entities) -> None:
    """Undeclare zenoh subscribers, queryables, publishers and tokens, each once, whatever the others do (the
    session may be closing already)."""
    for e in entities:
        try:
            e.undeclare()
        except Exception:
            pass


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for loopback endpoints)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(proc: subprocess.Popen, timeout_s: float = 60) -> dict:
    """The first JSON line a ``parkingtwin`` service command (``--json``, text stdout) prints: its "ready" line.
    Raises RuntimeError, with the process's stderr where it is piped, when it exits or stays silent first."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if line.startswith("{"):
            return json.loads(line)
        if proc.poll() is not None:
            err = proc.stderr.read()[-2000:] if proc.stderr is not None else ""
            raise RuntimeError(f"{' '.join(map(str, proc.args[:4]))} exited with {proc.returncode}: {err}")
    raise RuntimeError(f"{' '.join(map(str, proc.args[:4]))} printed no ready line in {timeout_s:.0f} s")

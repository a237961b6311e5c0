"""Network namespaces for partition tests: hosts made by the test (``ip netns``), joined by veth pairs, each link cut
and healed by taking its ends down and up. Only the test's own namespaces, interfaces and addresses
(10.213.<link>.0/24) are touched, and all of them are removed at :meth:`Net.close`."""

from __future__ import annotations

import os
import shutil
import subprocess

__all__ = ["Net", "netns_available"]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def netns_available() -> str | None:
    """None where namespaces can be made here (root, ``ip`` present), else why not."""
    if shutil.which("ip") is None:
        return "no `ip` (iproute2) on this machine"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"ptprobe{os.getpid()}"
    try:
        _ip("netns", "add", name)
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"`ip netns add` failed: {getattr(exc, 'stderr', exc)}"
    _ip("netns", "del", name)
    return None


class Net:
    """Hosts (namespaces named ``<tag>-<host>``; None is this process's own) and the links between them."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.hosts: list[str] = []
        self.links: dict[str, tuple[str | None, str, str | None, str]] = {}  # name -> (ns a, if a, ns b, if b)

    def host(self, name: str) -> str:
        ns = f"{self.tag}-{name}"
        _ip("netns", "add", ns)
        self.hosts.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")
        return ns

    def link(self, name: str, a: str | None, b: str | None) -> tuple[str, str]:
        """A veth pair between hosts ``a`` and ``b`` on a subnet of its own; returns the addresses of a and b."""
        k = len(self.links) + 1
        ia, ib = f"{self.tag[:8]}{k}a", f"{self.tag[:8]}{k}b"
        _ip("link", "add", ia, "type", "veth", "peer", "name", ib)
        addrs = (f"10.213.{k}.1", f"10.213.{k}.2")
        for ns, iface, addr in ((a, ia, addrs[0]), (b, ib, addrs[1])):
            if ns is not None:
                _ip("link", "set", iface, "netns", ns)
            _ip(*self._in(ns), "addr", "add", f"{addr}/24", "dev", iface)
            _ip(*self._in(ns), "link", "set", iface, "up")
        self.links[name] = (a, ia, b, ib)
        return addrs

    def cut(self, name: str) -> None:
        a, ia, b, ib = self.links[name]
        _ip(*self._in(a), "link", "set", ia, "down")
        _ip(*self._in(b), "link", "set", ib, "down")

    def heal(self, name: str) -> None:
        a, ia, b, ib = self.links[name]
        _ip(*self._in(a), "link", "set", ia, "up")
        _ip(*self._in(b), "link", "set", ib, "up")

    def run(self, host: str | None, argv: list[str]) -> list[str]:
        """``argv`` to be run inside ``host`` (``ip netns exec`` execs it: the process is the command itself)."""
        return argv if host is None else ["ip", "netns", "exec", host, *argv]

    @staticmethod
    def _in(ns: str | None) -> list[str]:
        return [] if ns is None else ["-n", ns]

    def close(self) -> None:
        for a, ia, _, _ in self.links.values():
            if a is None:
                subprocess.run(["ip", "link", "del", ia], capture_output=True, timeout=10)
        for ns in self.hosts:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        self.links.clear()
        self.hosts.clear()

"""Writing OSM XML: the generated lots of the sim, and small maps in tests."""

from __future__ import annotations

from pathlib import Path

__all__ = ["write_osm_xml"]


def write_osm_xml(path: str | Path, nodes: dict[int, tuple[float, float]], ways: list[tuple[int, list[int], dict]],
                  generator: str = "parkingtwin") -> Path:
    """Write nodes ``{id: (lon, lat)}`` and ways ``[(id, [node ids], tags)]`` as OSM XML 0.6."""
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", f"<osm version='0.6' generator='{generator}'>"]
    lines += [f"  <node id='{i}' lat='{lat!r}' lon='{lon!r}' />" for i, (lon, lat) in nodes.items()]
    for wid, refs, tags in ways:
        lines.append(f"  <way id='{wid}'>")
        lines += [f"    <nd ref='{r}' />" for r in refs]
        lines += [f"    <tag k='{k}' v='{v}' />" for k, v in tags.items()]
        lines.append("  </way>")
    lines.append("</osm>")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path

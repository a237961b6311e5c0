"""OSM XML to raw elements: nodes, ways and relations with their tags, and nothing interpreted yet."""

from __future__ import annotations

import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MapError

__all__ = ["Way", "Relation", "RawMap", "read_osm_xml"]


@dataclass(frozen=True)
class Way:
    id: str
    nodes: np.ndarray  # (N,) int64 indices into RawMap.lonlat
    tags: dict[str, str]

    @property
    def closed(self) -> bool:
        return len(self.nodes) >= 4 and self.nodes[0] == self.nodes[-1]


@dataclass(frozen=True)
class Relation:
    id: str
    members: tuple[tuple[str, str, str], ...]  # (type, ref, role)
    tags: dict[str, str]


@dataclass(frozen=True)
class RawMap:
    """The elements of one OSM file. ``lonlat`` is (N, 2) float64 in the file's own units (x = lon, y = lat)."""

    source: str
    lonlat: np.ndarray
    node_ids: tuple[str, ...]
    node_tags: dict[int, dict[str, str]]
    ways: tuple[Way, ...]
    relations: tuple[Relation, ...]

    def way_by_id(self) -> dict[str, Way]:
        return {w.id: w for w in self.ways}


def _tags(elem: ET.Element) -> dict[str, str]:
    return {t.get("k", ""): t.get("v", "") for t in elem.iter("tag")}


def read_osm_xml(path: str | Path) -> RawMap:
    """Parse an OSM XML file.

    Dangling node references are dropped with a warning (a way left with fewer than two nodes is dropped);
    a file that is not OSM XML, has no ways, or whose nodes are all at one point raises :class:`MapError`.
    """
    src = str(path)
    try:
        root = ET.parse(src).getroot()
    except FileNotFoundError:
        raise MapError(src, "file not found") from None
    except ET.ParseError as exc:
        raise MapError(src, f"not OSM XML ({exc})", "export the map from JOSM or osmium as .osm XML") from None
    if root.tag != "osm":
        raise MapError(src, f"not OSM XML (root element <{root.tag}>, expected <osm>)")

    ids, coords, node_tags = [], [], {}
    for n in root.iter("node"):
        try:
            coords.append((float(n.get("lon")), float(n.get("lat"))))
        except (TypeError, ValueError):
            raise MapError(src, f"node {n.get('id')} has no valid lat/lon") from None
        ids.append(n.get("id"))
        t = _tags(n)
        if t:
            node_tags[len(ids) - 1] = t
    lonlat = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(lonlat).all():
        raise MapError(src, "a node has a non-finite lat/lon")
    index = {nid: k for k, nid in enumerate(ids)}

    ways, dangling, dropped = [], 0, []
    for w in root.iter("way"):
        refs = [r.get("ref") for r in w.iter("nd")]
        found = [index[r] for r in refs if r in index]
        dangling += len(refs) - len(found)
        if len(found) < 2:
            dropped.append(w.get("id"))
            continue
        ways.append(Way(w.get("id"), np.asarray(found, dtype=np.int64), _tags(w)))
    if dangling:
        warnings.warn(f"{src}: {dangling} node references point at no node and were dropped"
                      + (f"; ways {', '.join(dropped[:5])} had too few nodes left and were dropped" if dropped else ""),
                      stacklevel=2)
    relations = tuple(
        Relation(r.get("id"), tuple((m.get("type", ""), m.get("ref", ""), m.get("role", "")) for m in r.iter("member")), _tags(r))
        for r in root.iter("relation"))

    if not ways:
        raise MapError(src, "the map has no ways", "a floor plan needs walls, a boundary or parking spaces drawn as ways")
    used = np.unique(np.concatenate([w.nodes for w in ways]))
    extent = np.ptp(lonlat[used], axis=0)
    if float(extent.max()) <= 1e-12:
        raise MapError(src, "all nodes of the map are at one point")
    return RawMap(src, lonlat, tuple(ids), node_tags, tuple(ways), relations)

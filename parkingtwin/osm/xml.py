"""OSM XML to raw elements: nodes, ways and relations with their tags, and nothing interpreted yet."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MapError

__all__ = ["Broken", "RawMap", "Relation", "Way", "read_osm_xml"]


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
class Broken:
    """An element the file holds but that cannot be used as drawn: ``kind`` "node", "way" or "relation"."""

    kind: str
    id: str
    tags: dict[str, str]
    reason: str
    kept: bool = False  # used all the same (a way that lost some of its nodes)


@dataclass(frozen=True)
class RawMap:
    """The elements of one OSM file.

    ``lonlat``: (N, 2) float64 in the file's own units (x = lon, y = lat), NaN where a node has none.
    ``local_xy``: (N, 2) float64 metres from ``local_x`` / ``local_y`` node tags (Autoware's Vector Map Builder
    writes them), NaN where a node has none. ``broken``: ways whose nodes are (partly) missing, repeated ids.
    """

    source: str
    lonlat: np.ndarray
    node_ids: tuple[str, ...]
    node_tags: dict[int, dict[str, str]]
    ways: tuple[Way, ...]
    relations: tuple[Relation, ...]
    generator: str = ""
    local_xy: np.ndarray | None = None
    broken: tuple[Broken, ...] = field(default=())

    def way_by_id(self) -> dict[str, Way]:
        return {w.id: w for w in self.ways}


def _tags(elem: ET.Element) -> dict[str, str]:
    return {t.get("k", ""): t.get("v", "") for t in elem.iter("tag")}


def _live(root: ET.Element, tag: str):
    """The file's elements of one kind, less those an editor marked deleted (JOSM's action="delete") or hidden."""
    return (e for e in root.iter(tag) if e.get("action") != "delete" and e.get("visible") != "false")


def _first_of_each(root: ET.Element, kind: str, broken: list[Broken]):
    """(id, tags, element) of the file's live elements of one kind; a repeated id keeps its first element, the
    others go to ``broken``."""
    seen = set()
    for e in _live(root, kind):
        eid, tags = e.get("id"), _tags(e)
        if eid is None or eid in seen:
            broken.append(Broken(kind, str(eid), tags, f"a {kind} without an id" if eid is None
                                 else f"a repeated {kind} id (the first is kept)"))
            continue
        seen.add(eid)
        yield eid, tags, e


def _number(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else np.nan
    except ValueError:
        return np.nan


def _parse(src: str) -> ET.Element:
    try:
        root = ET.parse(src).getroot()
    except FileNotFoundError:
        raise MapError(src, "file not found") from None
    except IsADirectoryError:
        raise MapError(src, "is a directory, not a map file") from None
    except ET.ParseError as exc:
        raise MapError(src, f"not OSM XML ({exc})", "export the map from JOSM or osmium as .osm XML") from None
    if root.tag != "osm":
        raise MapError(src, f"not OSM XML (root element <{root.tag}>, expected <osm>)")
    return root


def _nodes(root: ET.Element, broken: list[Broken]) -> tuple[list[str], np.ndarray, np.ndarray, dict[int, dict]]:
    ids, ll, local, node_tags = [], [], [], {}
    for nid, t, n in _first_of_each(root, "node", broken):
        ids.append(nid)
        ll.append((_number(n.get("lon")), _number(n.get("lat"))))
        local.append((_number(t.get("local_x")), _number(t.get("local_y"))))
        if t:
            node_tags[len(ids) - 1] = t
    lonlat = np.asarray(ll, dtype=np.float64).reshape(-1, 2)
    local_xy = np.asarray(local, dtype=np.float64).reshape(-1, 2)
    lonlat[~np.isfinite(lonlat).all(1)] = np.nan
    local_xy[~np.isfinite(local_xy).all(1)] = np.nan
    return ids, lonlat, local_xy, node_tags


def _ways(root: ET.Element, index: dict[str, int], usable: np.ndarray, broken: list[Broken]) -> list[Way]:
    ways = []
    for wid, tags, w in _first_of_each(root, "way", broken):
        refs = [r.get("ref") for r in w.iter("nd")]
        found = [index[r] for r in refs if r in index and usable[index[r]]]
        if len(found) < 2:
            lost = len(refs) - len(found)
            why = (f"{lost} of its {len(refs)} nodes are missing or have no coordinates" if lost
                   else f"a way of {len(refs)} node{'s' * (len(refs) != 1)}")
            broken.append(Broken("way", wid, tags, why))
            continue
        if len(found) < len(refs):
            broken.append(Broken("way", wid, tags, f"{len(refs) - len(found)} of its {len(refs)} nodes are missing or "
                                                   "have no coordinates", kept=True))
        ways.append(Way(wid, np.asarray(found, dtype=np.int64), tags))
    return ways


def _relations(root: ET.Element, broken: list[Broken]) -> list[Relation]:
    return [
        Relation(rid, tuple((m.get("type", ""), m.get("ref", ""), m.get("role", "")) for m in r.iter("member")), tags)
        for rid, tags, r in _first_of_each(root, "relation", broken)
    ]


def read_osm_xml(path: str | Path) -> RawMap:
    """Parse an OSM XML file.

    A node's coordinates are its ``lat``/``lon`` and, where tagged, its metric ``local_x``/``local_y``. Node
    references that point at no node or at a node without coordinates are dropped (a way left with fewer than
    two nodes is dropped); repeated ids keep their first element; both are listed in :attr:`RawMap.broken` for
    the reader's summary. A file that is not OSM XML, has no ways, or whose nodes are all at one point raises
    :class:`MapError`.
    """
    src = str(path)
    root = _parse(src)
    broken: list[Broken] = []
    ids, lonlat, local_xy, node_tags = _nodes(root, broken)
    has_local = np.isfinite(local_xy).all(1)
    usable = np.isfinite(lonlat).all(1) | has_local
    index = {nid: k for k, nid in enumerate(ids)}
    ways = _ways(root, index, usable, broken)
    relations = _relations(root, broken)
    if not ways:
        raise MapError(
            src, "the map has no ways", "a floor plan needs walls, a boundary or parking spaces drawn as ways"
        )
    used = np.unique(np.concatenate([w.nodes for w in ways]))
    xy = np.where(has_local[used, None], local_xy[used], lonlat[used]) if has_local[used].all() else lonlat[used]
    xy = xy[np.isfinite(xy).all(1)]
    if len(xy) == 0 or float(np.ptp(xy, axis=0).max()) <= 1e-12:
        raise MapError(src, "all nodes of the map are at one point")
    return RawMap(src, lonlat, tuple(ids), node_tags, tuple(ways), tuple(relations), root.get("generator", ""),
                  local_xy if has_local.any() else None, tuple(broken))

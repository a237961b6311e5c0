"""Tag profiles: the one place where a map's tags are given meaning.

A profile is a list of rules; each rule gives a role to the ways and relations whose tags match all of its
``key=value`` pairs (``*`` matches any value, ``a|b`` either). The first matching rule wins. Roles:

- ``boundary``: the outer limit of the floor (closed; its inside is floor unless something solid stands on it)
- ``floor``: floor areas (their union is the floor when the map has no boundary)
- ``wall``: closed ways are solid polygons, open ways are line walls buffered to ``wall_thickness_m``
- ``column``: solid
- ``parking_space``: a parking space polygon
- ``lane``: a driving lane (open ways and lanelet relations)
- ``marking``: painted or symbolic features kept for texturing (arrows, wheel stops, icons)
- ``ignore``: known and deliberately unused
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import MapError
from .xml import RawMap

__all__ = ["Rule", "TagProfile", "PROFILES", "ROLES", "get_profile", "detect_profile"]

ROLES = ("boundary", "floor", "wall", "column", "parking_space", "lane", "marking", "ignore")


@dataclass(frozen=True)
class Rule:
    role: str
    tags: tuple[tuple[str, str], ...]

    def matches(self, tags: dict[str, str]) -> bool:
        for key, want in self.tags:
            have = tags.get(key)
            if have is None or (want != "*" and have not in want.split("|")):
                return False
        return True


@dataclass(frozen=True)
class TagProfile:
    """A declared tag scheme. ``units``: ``geodetic`` (lat/lon degrees) or ``map`` (unitless, scaled from slots)."""

    name: str
    units: str
    rules: tuple[Rule, ...]
    level_key: str = "level"
    height_key: str = "height"

    def role(self, tags: dict[str, str]) -> str | None:
        for rule in self.rules:
            if rule.matches(tags):
                return rule.role
        return None


def _r(role: str, **tags: str) -> Rule:
    return Rule(role, tuple((k.replace("__", ":"), v) for k, v in tags.items()))


PROFILES: dict[str, TagProfile] = {
    "osm": TagProfile("osm", "geodetic", (
        _r("parking_space", amenity="parking_space"),
        _r("boundary", amenity="parking"),
        _r("column", indoor="column"),
        _r("column", building__part="column|pillar"),
        _r("wall", indoor="wall"),
        _r("wall", barrier="wall"),
        _r("wall", building__part="wall"),
        _r("floor", indoor="area|room|corridor|level"),
        _r("floor", building__part="*"),
        _r("lane", highway="service|parking_aisle"),
        _r("marking", road_marking="*"),
    )),
    "icpark": TagProfile("icpark", "map", (
        _r("boundary", sType="888"),
        _r("wall", sType="1000"),
        _r("parking_space", sType="1002"),
        _r("lane", sType="1001"),
        _r("marking", sType="100201|100202|4"),  # space-row outlines, wheel stops, lift and stair icons
        _r("ignore", sType="0|10"),  # the drawing's frame, the entrance symbols
    )),
    "lanelet2": TagProfile("lanelet2", "geodetic", (
        _r("wall", subtype="Walls|wall|walls"),
        _r("column", subtype="Columns|column|columns|pillar"),
        _r("floor", subtype="Floors|floor|floors"),
        _r("parking_space", subtype="parking|parking_spot|parking_space"),
        _r("lane", type="lanelet"),
        _r("ignore", subtype="Roofs|roof"),
    ), height_key="geom_height"),
}


def get_profile(name: str, source: str = "--profile") -> TagProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise MapError(source, f"unknown tag profile {name!r}", f"known: auto, {', '.join(PROFILES)}") from None


def detect_profile(raw: RawMap) -> TagProfile:
    """The profile that gives a structural role to the most ways and relations."""
    elements = [w.tags for w in raw.ways] + [r.tags for r in raw.relations]
    scores = {name: sum(p.role(t) not in (None, "ignore", "marking") for t in elements) for name, p in PROFILES.items()}
    best = max(scores, key=scores.get)
    if scores[best] == 0:
        raise MapError(raw.source, "no known tag profile matches this map's tags",
                       f"pass --profile {'|'.join(PROFILES)}, or add a profile to parkingtwin/osm/profiles.py")
    return PROFILES[best]

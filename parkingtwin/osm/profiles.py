"""Tag profiles: the one place where a map's tags are given meaning, one TOML file per scheme.

The shipped schemes are ``parkingtwin/osm/schemes/*.toml``; ``--profile FILE.toml`` reads a user's own in the
same form. A profile is a list of rules; each rule gives a role to the ways and relations whose tags match all
of its ``key = "value"`` pairs (``*`` matches any value, ``a|b`` either). The first matching rule wins; a
profile that ``extends`` another tries the other's rules after its own. A rule with ``detect = false`` reads tags
another scheme owns (Lanelet2 maps drawn in JOSM carry OSM's ``amenity=parking_space``): it gives roles but does not
count toward choosing the profile of a map. Roles:

- ``boundary``: the outer limit of the floor (closed; its inside is floor unless something solid stands on it)
- ``floor``: floor areas (their union is the floor when the map has no boundary)
- ``wall``: closed ways are solid polygons, open ways are line walls buffered to ``wall_thickness_m``
- ``column``: solid
- ``parking_space``: a parking space polygon (or an open way with a ``width`` tag: the space's axis)
- ``lane``: a driving lane (open ways and lanelet relations)
- ``marking``: painted or symbolic features kept for texturing (arrows, wheel stops, icons)
- ``ignore``: known and deliberately unused
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from ..errors import MapError
from .xml import RawMap

__all__ = ["PROFILES", "ROLES", "SCHEMES_DIR", "Rule", "TagProfile", "detect_profile", "get_profile", "load_profile"]

ROLES = ("boundary", "floor", "wall", "column", "parking_space", "lane", "marking", "ignore")
UNITS = ("geodetic", "map")
SCHEMES_DIR = Path(__file__).with_name("schemes")


@dataclass(frozen=True)
class Rule:
    role: str
    tags: tuple[tuple[str, str], ...]
    detect: bool = True  # counts toward detect_profile's choice

    def matches(self, tags: dict[str, str]) -> bool:
        for key, want in self.tags:
            have = tags.get(key)
            if have is None or (want != "*" and have not in want.split("|")):
                return False
        return True


@dataclass(frozen=True)
class TagProfile:
    """A declared tag scheme.

    ``units``: ``geodetic`` (lat/lon degrees) or ``map`` (unitless, scaled from slots); nodes that all carry
    ``local_x``/``local_y`` are read in those metres whatever the profile says. ``implicit_close``: polygons
    need not repeat their first node (Lanelet2). ``generators``: ``<osm generator>`` values that identify it.
    """

    name: str
    units: str
    rules: tuple[Rule, ...]
    level_key: str = "level"
    height_key: str = "height"
    implicit_close: bool = False
    generators: tuple[str, ...] = ()

    def role(self, tags: dict[str, str]) -> str | None:
        for rule in self.rules:
            if rule.matches(tags):
                return rule.role
        return None

    def detects(self, tags: dict[str, str]) -> bool:
        """Whether ``tags`` have a structural role by a rule that counts toward detection."""
        rule = next((r for r in self.rules if r.matches(tags)), None)
        return rule is not None and rule.detect and rule.role not in ("ignore", "marking")


def _field(doc: dict, key: str, kind: type, src: str, default=None):
    value = doc.get(key, default)
    if value is None or not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise MapError(src, f"key {key!r} must be a {kind.__name__}, not {value!r}")
    return value


def _rules(doc: dict, src: str) -> tuple[Rule, ...]:
    rules = doc.get("rules", [])
    if not isinstance(rules, list):
        raise MapError(src, "'rules' must be an array of tables ([[rules]])")
    out = []
    for k, r in enumerate(rules):
        where = f"rule {k + 1}"
        if not isinstance(r, dict) or r.get("role") not in ROLES:
            raise MapError(
                src,
                f"{where}: 'role' must be one of {', '.join(ROLES)}, "
                f"not {r.get('role') if isinstance(r, dict) else r!r}",
            )
        tags = r.get("tags")
        if not isinstance(tags, dict) or not tags or not all(isinstance(v, str) for v in tags.values()):
            raise MapError(src, f"{where}: 'tags' must be a non-empty table of key = \"value\" strings")
        detect = r.get("detect", True)
        if not isinstance(detect, bool):
            raise MapError(src, f"{where}: 'detect' must be true or false, not {detect!r}")
        out.append(Rule(r["role"], tuple(tags.items()), detect))
    return tuple(out)


def _parse_profile(doc: dict, src: str, seen: tuple[str, ...]) -> TagProfile:
    name = _field(doc, "name", str, src)
    units = _field(doc, "units", str, src)
    if units not in UNITS:
        raise MapError(src, f"key 'units' must be one of {', '.join(UNITS)}, not {units!r}")
    rules = _rules(doc, src)
    if "extends" in doc:
        base = _field(doc, "extends", str, src)
        path = Path(src).with_name(base) if base.endswith(".toml") else SCHEMES_DIR / f"{base}.toml"
        if str(path) in seen:
            raise MapError(src, f"profiles extend each other in a cycle ({' -> '.join(seen)})")
        rules += load_profile(path, seen + (src,)).rules
    if not rules:
        raise MapError(src, "the profile has no rules", "add [[rules]] tables with a role and tags")
    generators = doc.get("generators", [])
    if not isinstance(generators, list) or not all(isinstance(g, str) for g in generators):
        raise MapError(src, "key 'generators' must be an array of strings")
    return TagProfile(name, units, rules, _field(doc, "level_key", str, src, "level"),
                      _field(doc, "height_key", str, src, "height"),
                      _field(doc, "implicit_close", bool, src, False), tuple(generators))


def load_profile(path: str | Path, seen: tuple[str, ...] = ()) -> TagProfile:
    """A profile from a TOML file (the form of ``parkingtwin/osm/schemes/*.toml``)."""
    src = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise MapError(src, "profile file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, IsADirectoryError) as exc:
        raise MapError(src, f"not a TOML profile ({exc})") from None
    return _parse_profile(doc, src, seen + (src,))


@cache
def _shipped() -> dict[str, TagProfile]:
    return {p.stem: load_profile(p) for p in sorted(SCHEMES_DIR.glob("*.toml"))}


def get_profile(name: str, source: str = "--profile") -> TagProfile:
    """A shipped profile by name, or a user's by the path of its TOML file."""
    if name.endswith(".toml"):
        return load_profile(name)
    try:
        return _shipped()[name]
    except KeyError:
        raise MapError(source, f"unknown tag profile {name!r}",
                       f"known: auto, {', '.join(_shipped())}, or the path of a .toml profile") from None


PROFILES = _shipped()


def detect_profile(raw: RawMap) -> tuple[TagProfile, str]:
    """The profile of a map and why: the one naming the file's generator, else the one giving a structural role
    to the most ways and relations (a tie goes to the profile with fewer rules: one that extends another
    wins only where its own rules add something)."""
    named = [p for p in PROFILES.values() if raw.generator and raw.generator in p.generators]
    elements = [w.tags for w in raw.ways] + [r.tags for r in raw.relations]
    scores = {name: sum(p.detects(t) for t in elements) for name, p in PROFILES.items()}
    if named and scores[named[0].name] > 0:
        p = named[0]
        return p, f"the file's generator is {raw.generator!r}; {scores[p.name]} ways and relations have roles"
    best = max(scores, key=lambda n: (scores[n], -len(PROFILES[n].rules)))
    if scores[best] == 0:
        raise MapError(raw.source, "no known tag profile matches this map's tags",
                       f"pass --profile {'|'.join(PROFILES)} or a .toml profile (see parkingtwin/osm/schemes/)")
    others = ", ".join(f"{n} {s}" for n, s in sorted(scores.items(), key=lambda x: -x[1]) if n != best)
    local = raw.local_xy is not None and bool(np.isfinite(raw.local_xy).all(1).any())
    return PROFILES[best], (f"gives roles to {scores[best]} of {len(elements)} ways and relations ({others})"
                            + ("; nodes carry local_x/local_y" if local else ""))

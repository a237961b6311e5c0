"""Roles for a map's elements through its profile, and the level a floor plan is built from."""

from __future__ import annotations

import warnings
from typing import NamedTuple

from ..errors import MapError
from .profiles import PROFILES, TagProfile
from .report import Report
from .xml import RawMap, Relation, Way

__all__ = ["Element", "classify", "norm_level", "parse_levels", "report_broken", "report_unread", "select_level"]


class Element(NamedTuple):
    kind: str  # "way" | "rel"
    obj: Way | Relation
    role: str

    @property
    def eid(self) -> str:
        """The id the plan and the store use: ``w<id>`` for ways, ``r<id>`` for relations."""
        return ("w" if self.kind == "way" else "r") + self.obj.id


def classify(raw: RawMap, profile: TagProfile) -> list[Element]:
    """Every way and relation that has a role other than ``ignore``."""
    out = [Element("way", w, profile.role(w.tags)) for w in raw.ways]
    out += [Element("rel", r, profile.role(r.tags)) for r in raw.relations]
    return [e for e in out if e.role not in (None, "ignore")]


def parse_levels(value: str | None) -> list[str]:
    """A ``level`` tag's levels: ``"0;1"``, ``"0-2"`` (a range), ``"-1"`` (a negative level)."""
    if not value:
        return []
    out = []
    for part in value.replace(",", ";").split(";"):
        part = part.strip()
        if "-" in part[1:]:  # a range "0-2", not a negative level "-1"
            a, b = part[0] + part[1:].split("-", 1)[0], part[1:].split("-", 1)[1]
            try:
                lo, hi = int(float(a)), int(float(b))
                if hi - lo <= 1000:  # a level tag, not a typo spanning a million storeys
                    out += [str(x) for x in range(lo, hi + 1)]
                    continue
            except (ValueError, OverflowError):
                pass
        out.append(part)
    return [norm_level(x) for x in out if x]


def norm_level(x: str) -> str:
    """A level tag in one spelling: ``"1.0"`` and ``"1"`` are ``"1"``; a name stays as it is."""
    try:
        f = float(x)
        return str(int(f)) if f.is_integer() else str(f)
    except (ValueError, OverflowError):
        return x


def _level_key(x: str) -> tuple:
    try:
        return (0, float(x))
    except ValueError:
        return (1, x)


def _on_level(tags: dict[str, str], key: str, level: str | None) -> bool:
    return level is None or not tags.get(key) or level in parse_levels(tags.get(key))


def select_level(src: str, elements: list[Element], profile: TagProfile,
                 wanted: str | None) -> tuple[list[Element], tuple[str, ...], str | None]:
    """The elements on one level (untagged elements are on every level), the map's levels, the level chosen:
    ``wanted``, else the lowest (with a warning when there are several)."""
    key = profile.level_key
    levels = sorted({lv for e in elements if e.role != "marking" for lv in parse_levels(e.obj.tags.get(key))},
                    key=_level_key)
    level = norm_level(wanted) if wanted is not None else None
    if level is not None and levels and level not in levels:
        raise MapError(src, f"level {wanted!r} is not in the map", f"its levels: {', '.join(levels)}")
    if level is not None and not levels:  # (it would be read as the one floor, and the store would say level 3)
        raise MapError(src, f"level {wanted!r} is not in the map: it has no levels (no {key!r} tags)",
                       "leave --level out for a map of one floor")
    if level is None and levels:
        level = levels[0]
        if len(levels) > 1:
            warnings.warn(
                f"{src}: the map has levels {', '.join(levels)}; using level {level} (pass --level to choose)",
                stacklevel=3,
            )
    return [e for e in elements if _on_level(e.obj.tags, key, level)], tuple(levels), level


def report_broken(raw: RawMap, profile: TagProfile, level: str | None, report: Report) -> None:
    """Elements the XML reader could not use, and parking spaces mapped as points, into the report by role."""
    for b in raw.broken:
        role = profile.role(b.tags)
        if role in (None, "ignore") or not _on_level(b.tags, profile.level_key, level):
            continue
        eid = {"node": "n", "way": "w", "relation": "r"}[b.kind] + b.id
        (report.repair if b.kept else report.drop)(role, eid, b.reason)
    for k, tags in raw.node_tags.items():
        if profile.role(tags) == "parking_space" and _on_level(tags, profile.level_key, level):
            report.drop("parking_space", "n" + raw.node_ids[k], "a point, not an outline")


def _space_tag(tags: dict[str, str]) -> str | None:
    """``key=value`` by which some shipped scheme reads ``tags`` as a parking space, else None."""
    for p in PROFILES.values():
        rule = next((r for r in p.rules if r.matches(tags)), None)
        if rule is not None and rule.role == "parking_space":
            key = rule.tags[0][0]
            return f"{key}={tags[key]}"
    return None


def report_unread(raw: RawMap, profile: TagProfile, elements: list[Element], level: str | None,
                  report: Report) -> None:
    """Ways and relations on the level that ``profile`` gives no role but another shipped scheme reads as parking
    spaces, into the report as dropped (a space is never left out unsaid); a relation's member ways are the
    relation's."""
    members = {ref for e in elements if e.kind == "rel" for kind, ref, _ in e.obj.members if kind == "way"}
    for kind, items in (("w", raw.ways), ("r", raw.relations)):
        for obj in items:
            if profile.role(obj.tags) is not None or (kind == "w" and obj.id in members):
                continue
            tag = _space_tag(obj.tags)
            if tag is not None and _on_level(obj.tags, profile.level_key, level):
                report.drop("parking_space", kind + obj.id, f"tagged {tag}, which the {profile.name} scheme does "
                            "not read as a space (a --profile FILE.toml can add the rule)")

"""Occupancy against the sim's ground truth (``gt/scene.json``): accuracy of the observed spaces, and how many frames
after a car left or arrived its space's new state was reported.

GT per space and frame: a parked car's space is occupied throughout; a leaving car's space is occupied until its
manoeuvre starts, free once it has left; an arriving car's space is free until its manoeuvre starts, occupied once it
has arrived; during a manoeuvre the space is in transition and not scored. A space without a car is free.
"""

from __future__ import annotations

__all__ = ["gt_state", "occupancy_scores"]


def _seq(ref: str | None) -> int | None:
    try:
        return int(str(ref).rsplit("#", 1)[1])
    except (IndexError, ValueError):
        return None


def gt_state(scene: dict, space: str, frame: int) -> str | None:
    """"occupied", "free", or None (a car is pulling in or out)."""
    for v in scene["vehicles"]:
        if v.get("space") != space:
            continue
        if v["kind"] == "parked":
            return "occupied"
        ev = {name: f for f, name in v["events"]}
        start, end = ev.get(v["kind"]), ev.get("left" if v["kind"] == "leaving" else "arrived")
        if start is None or end is None:
            return None
        before, after = ("occupied", "free") if v["kind"] == "leaving" else ("free", "occupied")
        return before if frame < start else after if frame >= end else None
    return "free"


def occupancy_scores(scene: dict, spaces: dict[str, dict], changes: list[dict],
                     history: list | None = None) -> dict:
    """Scores of a tracker's final ``spaces`` snapshot and its ``changes`` (refs ``robot#frame``); ``history``
    ((ref, [spaces observed]) per frame) gives the report delays after a car left or arrived."""
    correct = scored = observed = 0
    wrong = []
    for sid, s in spaces.items():
        if s["state"] == "unknown":
            continue
        observed += 1
        f = _seq(s.get("last_observed_ref"))
        truth = gt_state(scene, sid, f) if f is not None else None
        if truth is None:
            continue
        scored += 1
        if truth == s["state"]:
            correct += 1
        else:
            wrong.append(sid)
    delays, missed, unseen = [], [], 0
    if history is not None:
        seen_at: dict[str, list[int]] = {}
        for ref, ids in history:
            f = _seq(ref)
            for sid in ids:
                seen_at.setdefault(sid, []).append(f)
        for v in scene["vehicles"]:
            if v["kind"] not in ("leaving", "arriving") or v.get("space") not in spaces:
                continue
            ev = {name: f for f, name in v["events"]}
            end = ev.get("left" if v["kind"] == "leaving" else "arrived")
            want = "free" if v["kind"] == "leaving" else "occupied"
            again = [f for f in seen_at.get(v["space"], []) if f is not None and f >= end]
            if end is None or not again:
                unseen += 1
                continue
            start = ev.get(v["kind"], end)
            hits = [_seq(c["ref"]) for c in changes if c["space"] == v["space"] and c["to"] == want
                    and (_seq(c["ref"]) or -1) >= start]
            if hits:
                delays.append(max(0, min(hits) - min(again)))
            else:
                missed.append(v["space"])
    return {"occupancy_accuracy": round(correct / scored, 4) if scored else None, "occupancy_observed": observed,
            "occupancy_scored": scored, "occupancy_wrong": wrong, "occupancy_spaces": len(spaces),
            "occupancy_change_delay_frames_max": max(delays) if delays else None,
            "occupancy_change_delays": delays, "occupancy_changes_missed": missed,
            "occupancy_changes_not_seen_again": unseen}

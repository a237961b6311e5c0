"""Access control per robot: zenoh's ACL has no "the user's own key" pattern, so the router writes one rule per robot.

The deploy file (``deploy/router.json5``) declares what robots may do once, on ``.../frames/*`` and ``.../acks/*``;
:func:`per_robot` turns each such rule of the robots' policy into one rule per robot user on ``.../frames/<user>``
(``.../acks/<user>``), with a subject and a policy of its own, so that robot-1 can put frames and declare liveliness
only as robot-1, and ask only what the workers hold of robot-1's frames.
"""

from __future__ import annotations

import copy

__all__ = ["ROBOTS_SUBJECT", "per_robot"]

ROBOTS_SUBJECT = "robots"
_FRAMES, _ACKS = "/frames/*", "/acks/*"
_OWN = (_FRAMES, _ACKS)


def _own_key_rule(rule: dict) -> bool:
    """A rule that lets its subject act on frame keys in the robot's name (puts, liveliness tokens), or on the
    robot's acks (what the workers hold of its frames: another robot's are not its business)."""
    sending = {"put", "delete", "liveliness_token"} & set(rule.get("messages", []))
    keys = rule.get("key_exprs", [])
    return (bool(sending) and any(k.endswith(_FRAMES) for k in keys)) or any(k.endswith(_ACKS) for k in keys)


def per_robot(acl: dict) -> dict:
    """``acl`` (the ``access_control`` object of a zenoh config) with each robot-owned frame rule narrowed to every
    robot user's own key. Rules, subjects and policies that are not the robots' frame rules are kept as they are.
    Returns a new dict; ``acl`` is not changed. Without a ``robots`` subject, ``acl`` is returned as it is."""
    acl = copy.deepcopy(acl)
    subjects = {s.get("id"): s for s in acl.get("subjects", [])}
    robots = subjects.get(ROBOTS_SUBJECT)
    if robots is None:
        return acl
    rules = {r.get("id"): r for r in acl.get("rules", [])}
    new_rules, new_subjects, new_policies, own_ids = [], [], [], set()
    for policy in acl.get("policies", []):
        if ROBOTS_SUBJECT not in policy.get("subjects", []):
            new_policies.append(policy)
            continue
        own = [rid for rid in policy.get("rules", []) if rid in rules and _own_key_rule(rules[rid])]
        own_ids.update(own)
        rest = [rid for rid in policy.get("rules", []) if rid not in own]
        if rest:
            new_policies.append({**policy, "rules": rest})
        for user in robots.get("usernames") or []:
            sid = f"{ROBOTS_SUBJECT}-{user}"
            if sid not in subjects:
                subjects[sid] = {"id": sid, "usernames": [user]}
                new_subjects.append(subjects[sid])
            ids = []
            for rid in own:
                r = copy.deepcopy(rules[rid])
                r["id"] = f"{rid}-{user}"
                r["key_exprs"] = [k[: -len("*")] + user if k.endswith(_OWN) else k for k in r["key_exprs"]]
                new_rules.append(r)
                ids.append(r["id"])
            if ids:
                new_policies.append({"rules": ids, "subjects": [sid]})
    used = {rid for p in new_policies for rid in p.get("rules", [])}  # a narrowed rule another subject still uses
    acl["rules"] = [r for r in acl.get("rules", []) if r.get("id") not in own_ids or r.get("id") in used] + new_rules
    acl["subjects"] = list(acl.get("subjects", [])) + new_subjects
    acl["policies"] = new_policies
    return acl


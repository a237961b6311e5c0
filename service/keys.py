"""The zenoh key space of one site and floor (DESIGN.md, "Zenoh key space")."""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

__all__ = ["Keys", "EVERY_WORKER"]

# a query every worker of the floor answers, each reply kept: workers sharing a floor (``--shard``) each hold some of
# its tiles and answer the manifest with those (zenoh's default asks the best-matching queryable and keeps one reply
# per key)
EVERY_WORKER = {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}


@dataclass(frozen=True)
class Keys:
    site: str
    floor: str

    @property
    def base(self) -> str:
        return f"parkingtwin/{self.site}/{self.floor}"

    def frames(self, robot: str = "*") -> str:
        """Robot -> worker frames; also the robots' liveliness tokens."""
        return f"{self.base}/frames/{robot}"

    def handoff(self, worker: str = "*", robot: str = "*") -> str:
        """Worker -> worker: a kept frame of ``robot`` that peer ``worker`` lacks (after a partition; only workers may
        put here, and no dashboard sees it: it is a camera frame)."""
        return f"{self.base}/handoff/{worker}/{robot}"

    def is_handoff(self, key: str) -> bool:
        return key.startswith(f"{self.base}/handoff/")

    def acks(self, robot: str = "*") -> str:
        """Queryable (every worker): which of ``robot``'s frames its written checkpoints hold, per range, and which it
        refused (service/durable.py); a robot asks only of its own."""
        return f"{self.base}/acks/{robot}"

    def tile(self, key: str = "*") -> str:
        """Tile updates (worker -> all), and the queryable for each tile's newest state."""
        return f"{self.base}/tiles/{key}"

    @property
    def manifest(self) -> str:
        return f"{self.base}/manifest"

    def status(self, worker: str = "*") -> str:
        """Worker status (published and queryable); also the workers' liveliness tokens."""
        return f"{self.base}/status/{worker}"

    def owner(self, tile_range: str = "*", worker: str = "*") -> str:
        """Liveliness tokens: ``<i>of<n>``, a range of the floor's tiles, is held by ``worker`` (service/shards.py)."""
        return f"{self.base}/owners/{tile_range}/{worker}"

    def reset(self, key: str = "*") -> str:
        """Queryable (operators, under the service's access rule): forget a tile's fused colours."""
        return f"{self.base}/admin/reset/{key}"

    @property
    def occupancy(self) -> str:
        return f"{self.base}/occupancy"

    @property
    def trajectories(self) -> str:
        """Queryable: each robot's recent trail of poses (service/trajectories.py)."""
        return f"{self.base}/trajectories"

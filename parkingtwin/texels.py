"""Where a texel's colour comes from: the codes a bake gives each texel and a GLB carries beside its textures."""

from __future__ import annotations

from enum import IntEnum

__all__ = ["TexelState"]


class TexelState(IntEnum):
    """Where a texel's colour comes from, best first after ``PRIOR``: the codes of the GLB's texel-state images."""

    PRIOR = 0  # nothing seen it or near it: the map's drawing (floor) or a neutral colour
    OBSERVED = 1  # the observed tier: the paper's fusion
    FALLBACK = 2  # the fallback tier only: views outside the paper's incidence window
    INFERRED = 3  # never seen: inferred from seen texels of the same surface nearby (parkingtwin.inpaint)

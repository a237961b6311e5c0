"""A plausible colour for texels no frame has seen: push-pull inpainting of the seen texels' gain over the prior.

The floor's prior is the map's drawing (grey floor, white space outlines, yellow markings); the walls' and the
ceiling's is one neutral colour. What the frames show differs from it by the lot's lighting and the paint's wear,
which vary slowly across a surface, and by the paint itself (a lot's outlines may be yellow where the drawing has
white): so an unseen texel takes its prior times the gain (per channel, ``seen / prior``) of the seen texels nearby
that have the same prior colour (the nearest of the drawing's ``palette``; every seen texel where none of its colour
was seen). The gain is filled by push-pull (Gortler et al., "The Lumigraph", 1996; Grossman and Dally, 1998): a
pyramid of 2 x 2 sums of the seen gains and their weights, then from the coarsest level down each texel blends its
level's average with the coarser level upsampled, the more of its own the more seen texels its block holds (all of
it from one on). Near seen texels the gain is theirs, farther away that of a wider neighbourhood. Gains are filled in
log space (they average as their geometric mean) on blocks of ``_BLOCK`` x ``_BLOCK`` texels (the gain varies
slowly; 16 times less work) and read back bilinearly; within one texture (a tile's floor or ceiling with a border of
its neighbours', its walls laid end to end). Walls are filled along their rows first (``along_rows``): their paint
runs in bands at one height (a green band, hazard stripes at the foot of a column) that a fill from every side
averages away. Seen texels are never changed.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .texels import TexelState

__all__ = ["push_pull", "prior_kinds", "infer_unseen"]

_MIN_PRIOR = 16.0  # a prior channel darker than this (0..255) is read as this: the gain stays finite
_GAIN_RANGE = (0.1, 4.0)  # a gain outside this is a seen texel unlike its prior (a stain, a sign), not lighting
_BLOCK = 4  # texels per side of the blocks the gain is filled on
_ROW_BLOCK = (2, 4)  # (rows, columns) of the blocks a gain filled along rows is filled on
_ROW_BLEND = 3  # block rows an unseen block's gain filled along rows is averaged over
_FALLBACK_SOURCE = 0.1  # the weight of a fallback-tier texel as a source of the gain (an observed-tier one: 1)


def push_pull(values: torch.Tensor, weight: torch.Tensor, kernel: tuple[int, int] = (2, 2)) -> torch.Tensor:
    """Fill the texels of no weight from those of some weight nearby.

    Args:
        values: (C, H, W) float32, each texel's value (a mean where its weight counts several samples).
        weight: (H, W) float32 non-negative (or bool): how many samples each value holds; 0 unknown.
        kernel: the blocks each level sums, (rows, columns): (2, 2) fills from every side; (1, 2) along each row
            only (a row nothing in it is known stays as it is), (2, 1) along each column.

    Returns:
        (C, H, W) float32: ``values`` where the weight is 1 or more, elsewhere blended with (weight 0: all of) the
        push-pull fill; ``values`` unchanged where nothing is known.
    """
    if values.ndim != 3 or weight.shape != values.shape[1:]:
        raise ValueError(f"values (C, H, W) and weight (H, W) expected, got {tuple(values.shape)}, "
                         f"{tuple(weight.shape)}")
    w = weight.to(values.dtype)[None]
    if not bool((w > 0).any()):
        return values
    v = values * w
    levels = [(v, w)]
    pooled = [d for d, k in enumerate(kernel) if k > 1]
    while any(v.shape[1 + d] > 1 for d in pooled):  # push: block sums of the weighted values and of the weights
        v, w = (F.avg_pool2d(a[None], kernel, ceil_mode=True, divisor_override=1)[0] for a in (v, w))
        levels.append((v, w))
    top, fill = w, v / w.clamp_min(1e-12)
    for v, w in reversed(levels):  # pull: the level's own average where its block holds a seen texel's worth
        up = F.interpolate(fill[None], size=v.shape[-2:], mode="bilinear", align_corners=False)[0]
        a = w.clamp(max=1.0)
        fill = v / w.clamp_min(1e-12) * a + up * (1 - a)
    return torch.where(top > 0, fill, values)  # (the rows or columns nothing is known in, as they were)


def _gain_field(log_gain: torch.Tensor, weight: torch.Tensor, along_rows: bool = False) -> torch.Tensor:
    """(3, H, W) the push-pull fill of ``log_gain`` (3, H, W) from the texels of some ``weight`` (H, W), on
    blocks; ``along_rows``: each row from the seen texels of its own row (rows none of whose texels was seen from
    the nearest rows that were), on blocks of ``_ROW_BLOCK``."""
    H, W = weight.shape
    w = weight[None]
    block = _ROW_BLOCK if along_rows else (_BLOCK, _BLOCK)
    pool = lambda a: F.avg_pool2d(a[None], block, ceil_mode=True, divisor_override=1)[0]  # noqa: E731
    count = pool(w)
    mean = pool(log_gain * w) / count.clamp_min(1e-12)
    if along_rows:
        filled = push_pull(mean, count[0], (1, 2))
        rows = (count[0].sum(1, keepdim=True) > 0).expand_as(count[0])
        filled = push_pull(filled, rows, (2, 1))
        # rows filled one by one streak where their nearest seen blocks differ by noise: blend neighbouring rows
        k = _ROW_BLEND
        blended = F.avg_pool2d(filled[None], (k, 1), stride=1, padding=(k // 2, 0), count_include_pad=False)[0]
        filled = torch.where(count > 0, filled, blended)
    else:
        filled = push_pull(mean, count[0])
    return F.interpolate(filled[None], size=(H, W), mode="bilinear", align_corners=False)[0]


def _prior_tensor(prior: np.ndarray | tuple[int, int, int], shape: tuple[int, int],
                  device: torch.device | str) -> torch.Tensor:
    """(3, H, W) float32 the prior (one colour or (H, W, 3) uint8), its channels no darker than ``_MIN_PRIOR``."""
    prior = np.asarray(prior, np.uint8)
    p = torch.tensor(prior.reshape(-1, 3) if prior.ndim == 1 else prior, device=device).float()
    return (p.permute(2, 0, 1) if prior.ndim == 3 else p.reshape(3, 1, 1)).expand(3, *shape).clamp_min(_MIN_PRIOR)


def prior_kinds(prior: np.ndarray, palette: np.ndarray, device: torch.device | str = "cpu") -> np.ndarray:
    """(H, W) uint8: the index of the ``palette`` (P <= 256, 3) colour nearest each texel of ``prior`` (H, W, 3)
    uint8. A texture's prior does not change: computed once per texture, given to :func:`infer_unseen` at each bake
    (47 ms of a demo tile's one-thread bake when it was found there each time).

    A running minimum: torch's argmin over the first dimension of a (P, H, W) stack is ten times slower on the CPU.
    """
    if prior.ndim != 3 or prior.shape[2] != 3 or not 0 < len(palette) <= 256:
        raise ValueError(f"prior (H, W, 3) and palette (P <= 256, 3) expected, got {prior.shape}, {palette.shape}")
    p = _prior_tensor(prior, prior.shape[:2], device)
    pal = torch.as_tensor(np.asarray(palette, np.float32), device=device)
    best = (p - pal[0, :, None, None]).square_().sum(0)
    kind = torch.zeros(best.shape, dtype=torch.uint8, device=p.device)
    for k in range(1, len(pal)):
        d = (p - pal[k, :, None, None]).square_().sum(0)
        kind.masked_fill_(d < best, k)
        best = torch.minimum(best, d)
    return kind.cpu().numpy()


def infer_unseen(image: np.ndarray, state: np.ndarray, prior: np.ndarray | tuple[int, int, int],
                 device: torch.device | str = "cpu", kinds: np.ndarray | None = None,
                 along_rows: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Colour the texels no frame saw from the seen ones of the same texture.

    Args:
        image: (H, W, 3) uint8 sRGB, the seen texels' colours (``state`` OBSERVED or FALLBACK). state: (H, W) uint8
            :class:`~parkingtwin.fusion.TexelState`. prior: (H, W, 3) uint8 the prior texture, or one colour.
        kinds: (H, W) uint8 the kind of each texel's prior colour (:func:`prior_kinds`): a texel takes the gain of
            the seen texels of its own kind, where any was seen (None: one kind).
        along_rows: fill each row from its own seen texels first (walls laid end to end, rows at one height: a
            wall's paint runs in bands along it), then the rows none was seen in from the nearest that were.

    Returns:
        image (H, W, 3) uint8 with every unseen texel inferred, and its state (H, W) uint8 with those INFERRED; the
        inputs unchanged where nothing in the texture was seen.
    """
    if image.ndim != 3 or image.shape[2] != 3 or state.shape != image.shape[:2] or (
            kinds is not None and kinds.shape != state.shape):
        raise ValueError(f"image (H, W, 3), state and kinds (H, W) expected, got {image.shape}, {state.shape}, "
                         f"{None if kinds is None else kinds.shape}")
    seen = (state == TexelState.OBSERVED) | (state == TexelState.FALLBACK)
    if not seen.any() or seen.all():
        return image, state
    p = _prior_tensor(prior, state.shape, device)
    img = torch.as_tensor(image, device=device).permute(2, 0, 1).float()
    st = torch.as_tensor(np.ascontiguousarray(state), device=device)
    # a grazing view's colour is the less sure (shadows of cars beside it): a source where no observed tier is near
    known = torch.where(st == TexelState.OBSERVED, 1.0, torch.where(st == TexelState.FALLBACK, _FALLBACK_SOURCE, 0.0))
    log_gain = (img.clamp_min(1.0) / p).clamp(*_GAIN_RANGE).log()
    gain = _gain_field(log_gain, known, along_rows)
    if kinds is not None:
        kind = torch.as_tensor(np.ascontiguousarray(kinds), device=device)
        for k in np.unique(kinds[seen]) if int(kinds.max()) > 0 else ():
            mine = torch.where(kind == int(k), known, 0.0)  # a kind none of whose texels was seen: every seen one's
            gain = torch.where(kind == int(k), _gain_field(log_gain, mine, along_rows), gain)
    out = (p * gain.exp()).clamp(0, 255).add_(0.5).to(torch.uint8)
    filled = out.permute(1, 2, 0).cpu().numpy()
    return np.where(seen[..., None], image, filled), np.where(seen, state, np.uint8(TexelState.INFERRED))

"""M_tex accumulators: every sample's fusion state is a vector of sums, so frames commute and stores merge by adding.

Channels (``CHANNELS``), per surface sample, for weights ``w`` of one observation:

- ``w``, ``w_L``, ``w_a``, ``w_b``: LAB with plain weights (the paper's Cfg B)
- ``wg``, ``wg_L``: luminance with power-flattened weights ``w**gamma`` (gamma 0.5; the full system, Cfg C)
- ``w_R``, ``w_G``, ``w_B``: the sRGB baseline (Cfg A)
- ``w_Y``: linear luminance (ours): what a frame's exposure is estimated against (:mod:`parkingtwin.selfcal`; a mean
  of L* is not one of luminance, and the difference, from the texture and noise within a sample, carried a bias of
  0.005 stops into each estimate; by the exact transfer function, as the frame's side is)
- ``n``: observation count
- ``w2``, ``w2_L``, ``w2_a``, ``w2_b``: the fallback tier, LAB with plain weights, of the observations outside the
  paper's incidence window but inside ``WeightParams.fallback_angle_zero_deg`` (ours, issue 17): a sample shows it
  only while its observed tier is empty, so the paper's fusion (channels ``w`` to ``n``) stays exactly the paper's
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from .color import lab_to_srgb, srgb_luminance, srgb_to_lab
from .params import ColourMode, FusionParams, WeightParams  # with the other parameters, for one TOML file
from .texels import TexelState  # the codes resolve_tiers gives

__all__ = ["CHANNELS", "C", "ColourMode", "FusionParams", "WeightParams", "channel_sums", "observation_sums",
           "accumulate", "first_tier_means", "resolve", "resolve_tiers", "fusion_weights", "image_quality", "brighter",
           "depth_gradient",
           "frame_weights", "colour_pixels", "vehicle_guard"]

CHANNELS = ("w", "w_L", "w_a", "w_b", "wg", "wg_L", "w_R", "w_G", "w_B", "w_Y", "n", "w2", "w2_L", "w2_a", "w2_b")
C = len(CHANNELS)
_I = {name: k for k, name in enumerate(CHANNELS)}


def channel_sums(lab: torch.Tensor, rgb: torch.Tensor, weight: torch.Tensor,
                 params: FusionParams = FusionParams(), fallback: torch.Tensor | None = None) -> torch.Tensor:
    """Per-observation contributions to the accumulators, channel-first as the accumulators are.

    Args:
        lab: (M, 3) CIELAB of the observations. rgb: (M, 3) their sRGB in [0, 1]. weight: (M,) non-negative weights;
            an observation of weight 0 adds nothing, its count included. fallback: (M,) bool, the observations of
            the fallback tier (their weight goes to ``w2`` ... only); None: all observed-tier.

    Returns:
        (C, M) float32, contiguous.
    """
    w = weight.float()
    out = torch.empty((C, len(w)), dtype=torch.float32, device=w.device)
    out[_I["w2"]:] = 0
    if fallback is not None:  # the fallback tier's few observations: their sums apart, their observed tier's 0
        k = fallback.to(w.device).nonzero().squeeze(1)
        wk = w[k]
        out[_I["w2"], k] = wk
        out[_I["w2_L"]:_I["w2_b"] + 1, k] = lab[k].T * wk
        w = w.index_fill(0, k, 0.0)
    wg = w.sqrt() if params.gamma_L == 0.5 else w.pow(params.gamma_L)
    out[_I["w"]] = w
    torch.mul(lab.T, w, out=out[_I["w_L"]:_I["w_b"] + 1])
    out[_I["wg"]] = wg
    torch.mul(lab[:, 0], wg, out=out[_I["wg_L"]])
    torch.mul(rgb.T, w, out=out[_I["w_R"]:_I["w_B"] + 1])
    torch.mul(srgb_luminance(rgb), w, out=out[_I["w_Y"]])
    out[_I["n"]] = w > 0
    return out


def observation_sums(rgb: torch.Tensor, weight: torch.Tensor, params: FusionParams = FusionParams()) -> torch.Tensor:
    """Per-observation contributions to the accumulators.

    Args:
        rgb: (M, 3) sRGB in [0, 1]. weight: (M,) non-negative fusion weights.

    Returns:
        (M, C) float32 rows to add into the accumulators (the transpose of :func:`channel_sums`).
    """
    return channel_sums(srgb_to_lab(rgb.float()), rgb.float(), weight, params).T


def accumulate(acc: torch.Tensor, index: torch.Tensor, sums: torch.Tensor) -> None:
    """Add observation ``sums`` (M, C) into ``acc`` (C, K) at flat sample ``index`` (M,), in place; repeats add up.

    Index and sums move to the accumulators' device. The fallback tier's channels (``w2`` on) are added only for the
    observations that have weight there: every other observation's are 0 (:func:`channel_sums`); adding them too
    took a frame's recorded calls 0.90 ms each against 0.79.
    """
    src, index, k = sums.T.to(acc.device, acc.dtype), index.to(acc.device), _I["w2"]
    acc[:k].index_add_(1, index, src[:k].contiguous())  # a contiguous source adds twice as fast
    second = torch.nonzero(src[k] > 0).squeeze(1)
    if len(second):
        acc[k:].index_add_(1, index[second], src[k:, second])


def brighter(acc: torch.Tensor, gain: float) -> torch.Tensor:
    """Accumulators ``acc`` (C, K) as if every observation added into them had been ``gain`` times brighter in linear
    light (taken at an exposure ``gain`` times longer); a new tensor. The weights do not depend on colour, so each
    sum follows its colour: ``w_Y`` times ``gain``; L*, a*, b* (both tiers) by CIELAB's cube root, L* + 16, a* and b*
    times ``gain ** (1/3)`` (exact for colours above L* 8, where the cube root holds); the sRGB sums times
    ``gain ** (1 / 2.2)`` (sRGB's curve as a power: within 3 % of the largest sum for mid-tones at a gain of 1.7,
    tests/test_fusion.py)."""
    out = acc.clone()
    if gain == 1.0:
        return out
    k = float(gain) ** (1 / 3)
    for w, lab in (("w", ("w_L", "w_a", "w_b")), ("wg", ("wg_L",)), ("w2", ("w2_L", "w2_a", "w2_b"))):
        for name in lab:
            out[_I[name]] *= k
        out[_I[lab[0]]] += 16 * (k - 1) * acc[_I[w]]  # (L* + 16) scales, not L*
    out[_I["w_R"]:_I["w_B"] + 1] *= float(gain) ** (1 / 2.2)
    out[_I["w_Y"]] *= float(gain)
    return out


def first_tier_means(acc: torch.Tensor, index: torch.Tensor, min_weight: float, srgb: bool = False) -> torch.Tensor:
    """(M, 1) float32: the observed tier's plain mean linear luminance Y in [0, 1] (``w_Y``) at flat samples ``index``
    (M,) of accumulators ``acc`` (C, K), or with ``srgb`` (M, 4) with Cfg A's sRGB means in [0, 1] after it; NaN
    where a sample holds less than ``min_weight`` of fused weight. Reads only those channels (each a random gather
    across the tile)."""
    rows = [_I["w"], _I["w_Y"]] + ([_I["w_R"], _I["w_G"], _I["w_B"]] if srgb else [])
    a = torch.stack([acc[r].index_select(0, index.to(acc.device)) for r in rows]).double()
    means = (a[1:] / a[0].clamp(min=1e-12)).T
    return means.float().masked_fill_((a[0] < min_weight)[:, None], float("nan")).cpu()


def resolve(acc: torch.Tensor, mode: ColourMode = ColourMode.C) -> tuple[torch.Tensor, torch.Tensor]:
    """Colours of the observed tier (the paper's fusion) from accumulators.

    Args:
        acc: (C, K). mode: ``A`` (sRGB average), ``B`` (LAB average), ``C`` (LAB, power-flattened luminance).

    Returns:
        rgb: (K, 3) sRGB in [0, 1] (0 where unobserved) and observed: (K,) bool.
    """
    mode = mode if isinstance(mode, ColourMode) else ColourMode.of(mode)  # (a string from a caller outside)
    observed = acc[_I["w"]] > 0
    a = acc[:, observed]  # only observed samples are converted
    w = a[_I["w"]]
    if mode is ColourMode.A:
        rgb = (a[[_I["w_R"], _I["w_G"], _I["w_B"]]] / w).T.clamp(0, 1)
    else:
        L = a[_I["w_L"]] / w if mode is ColourMode.B else a[_I["wg_L"]] / a[_I["wg"]]
        rgb = lab_to_srgb(torch.stack([L, a[_I["w_a"]] / w, a[_I["w_b"]] / w], 1))
    out = torch.zeros((acc.shape[1], 3), dtype=rgb.dtype, device=acc.device)
    out[observed] = rgb
    return out, observed


def resolve_tiers(acc: torch.Tensor, mode: ColourMode = ColourMode.C) -> tuple[torch.Tensor, torch.Tensor]:
    """Colours from accumulators, the fallback tier where the first is empty.

    Args:
        acc: (C, K). mode: the observed tier's, as :func:`resolve`; the fallback tier is a plain LAB average.

    Returns:
        rgb: (K, 3) sRGB in [0, 1] (0 where neither tier saw the sample) and state: (K,) uint8 :class:`TexelState`
        (``OBSERVED``, ``FALLBACK`` or ``PRIOR``).
    """
    rgb, observed = resolve(acc, mode)
    state = observed.to(torch.uint8) * int(TexelState.OBSERVED)
    second = ~observed & (acc[_I["w2"]] > 0)
    if second.any():
        a = acc[_I["w2"]:, second]
        rgb[second] = lab_to_srgb((a[1:] / a[0]).T).to(rgb.dtype)
        state[second] = int(TexelState.FALLBACK)
    return rgb, state


def fusion_weights(cos_incidence: torch.Tensor, distance: torch.Tensor, gradient: torch.Tensor, quality: float,
                   params: WeightParams = WeightParams()) -> torch.Tensor:
    """w = w_theta * w_d * w_q * w_g for (M,) observations.

    Args:
        cos_incidence: cosine between the surface normal and the direction to the camera. distance: metres.
        gradient: depth gradient at the pixel, metres per pixel. quality: the frame's q in [0, 1].
    """
    a0, a1 = np.radians(params.angle_full_deg), np.radians(params.angle_zero_deg)
    c0, c1 = float(np.cos(a0)), float(np.cos(a1))
    # w_theta: 1 up to a0, a raised cosine to 0 at a1; clamping the cosine to [cos a1, cos a0] covers both ends
    # (in place: a third of the time of the plain expression)
    w = torch.arccos(cos_incidence.clamp(c1, c0)).sub_(a0).mul_(np.pi / (a1 - a0)).cos_().add_(1).mul_(0.5)
    w.masked_fill_(cos_incidence <= c1, 0.0)  # exactly 0, not cos(pi) rounding
    w.div_(distance.div(params.distance_m).square_().add_(1))  # w_d = 1 / (1 + (d / d0)^2)
    w.mul_((gradient - params.gradient_m_per_px).clamp_(min=0).square_().mul_(-2).exp_())  # w_g
    return w.mul_(float(quality) ** params.quality_power)


def image_quality(gray: np.ndarray, params: WeightParams = WeightParams()) -> float:
    """q in [0, 1] of one frame from its own pixels only (streaming: no whole-sequence normalisation).

    Sharpness ``1 - exp(-var(Laplacian) / sharp_scale)`` (luminance in [0, 1]) times exposure
    ``1 - 2 (share under 10 + share over 245)``.

    Args:
        gray: (H, W) uint8 luminance.
    """
    lap = cv2.Laplacian(gray, cv2.CV_32F, ksize=1)[1:-1, 1:-1]  # the 4-neighbour Laplacian, on the interior
    var = float(cv2.meanStdDev(lap)[1][0, 0]) ** 2 / 255.0**2
    sharp = 1.0 - float(np.exp(-var / params.sharp_scale))
    hist = cv2.calcHist([gray], [0], None, [256], [0, 256]).reshape(-1)
    bad = float(hist[:10].sum() + hist[246:].sum()) / gray.size
    return max(0.0, min(1.0, sharp * (1.0 - 2.0 * bad)))


def depth_gradient(depth: np.ndarray, static_depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 |grad D| in metres per pixel (Sobel / 8) of the observed depth, D_M filling its holes.

    Args:
        depth: (H, W) float32 observed metres, 0 invalid. static_depth: (H, W) float32 D_M.
    """
    d = np.where(depth > 0, depth, static_depth).astype(np.float32, copy=False)
    gx, gy = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3)
    return cv2.magnitude(gx, gy) * np.float32(1 / 8)


def frame_weights(
    rgb: np.ndarray,
    depth: np.ndarray,
    static_depth: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    eye: np.ndarray,
    pixels: tuple[np.ndarray, np.ndarray],
    params: WeightParams = WeightParams(),
) -> torch.Tensor:
    """The fusion weights of a frame's observations of surface points.

    Args:
        rgb: (H, W, 3) uint8 frame. depth: (H, W) observed metres (0 invalid). static_depth: (H, W) D_M.
        points, normals: (M, 3) the observed surface points and their unit normals (world). eye: (3,) camera centre.
        pixels: (rows, cols), each (M,): the pixel of each observation.

    Returns:
        (M,) float32 weights (the frame's quality q, computed from its own pixels, included).
    """
    rows, cols = pixels
    view = (eye - points).astype(np.float32)
    dist = np.sqrt(np.einsum("ij,ij->i", view, view))
    cos_inc = np.abs(np.einsum("ij,ij->i", normals, view)) / np.maximum(dist, 1e-9)
    grad = depth_gradient(depth, static_depth).reshape(-1)[rows * depth.shape[1] + cols]
    q = image_quality(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), params)
    return fusion_weights(
        torch.from_numpy(cos_inc).float(), torch.from_numpy(dist).float(), torch.from_numpy(grad).float(), q, params
    )


def vehicle_guard(mask: np.ndarray, guard_px: int) -> np.ndarray:
    """(H, W) bool: the vehicle ``mask`` (H, W) bool grown by ``guard_px`` at 1280 wide, scaled to the width and rounded
    up: a guard is never narrower than asked (binned to 640, the authors' 5 px are 3, not 2; at 2 the mask's missed
    edge pixels that still gave colour were 0.10 % of a region's vehicle pixels, at 3 0.03 %)."""
    r = max(1, int(np.ceil(guard_px * mask.shape[1] / 1280.0 - 1e-9)))  # (less a hair: 5 px at 1280 stay 5)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def colour_pixels(depth: np.ndarray, static_depth: np.ndarray, mask: np.ndarray, params: FusionParams = FusionParams(),
                  guard_px: int = 5) -> np.ndarray:
    """(H, W) bool: the pixels whose colour may be fused.

    A pixel gives colour when it is off the vehicle mask and its guard band (``guard_px`` at 1280 wide, scaled), on the
    model, and its depth agrees with the model's. A depth hole (0) gives colour only where the mean depth of its
    observed neighbours agrees and they are at least ``hole_support`` of its window: dark car bodies are mostly holes,
    and their colour must not reach the wall behind them, nor the floor below them through the floor pixels at their
    rim; a hole with no observed neighbour gives none.

    Args:
        depth: (H, W) float32 observed metres, 0 invalid. static_depth: (H, W) D_M, 0 off the model.
        mask: (H, W) bool vehicle pixels.
    """
    H, W = depth.shape
    scale = W / 1280.0
    guard = vehicle_guard(mask, guard_px)
    valid = depth > 0
    win = (max(3, int(round(params.hole_window_px * scale))) | 1,) * 2
    num = cv2.boxFilter(depth, -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(valid.astype(np.float32), -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)
    d = np.where(valid, depth, num / np.maximum(den, 1.0))
    held = den >= max(0.5, params.hole_support * win[0] * win[1])
    return (static_depth > 0) & ~guard & (valid | held) & (np.abs(d - static_depth) < params.agree_m)

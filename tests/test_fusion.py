"""Which pixels may give colour: depth agreement, depth holes judged by their neighbours, the guard band."""

import numpy as np

from parkingtwin.fusion import FusionParams, colour_pixels


def _scene():
    """A wall at 10 m; a dark car at 6 m in front of it whose body is a depth hole with 20 % observed pixels (the
    sim's dark bodies), and the mask a little inside the car's outline."""
    rng = np.random.default_rng(0)
    dm = np.full((360, 1280), 10.0, np.float32)
    depth = dm.copy()
    car = (slice(150, 270), slice(400, 700))
    depth[car] = np.where(rng.random((120, 300)) < 0.2, 6.0, 0.0)
    depth[40:44, 1000:1004] = 0.0  # a small hole in the wall (a textureless patch)
    mask = np.zeros(dm.shape, bool)
    mask[160:260, 410:690] = True
    return depth, dm, mask, car


def test_holes_take_their_neighbours_depth():
    depth, dm, mask, car = _scene()
    use = colour_pixels(depth, dm, mask)
    assert use[40:44, 1000:1004].all()  # holes whose neighbours see the wall give colour
    # the car's holes (neighbours at 6 m) give none, but for a few corner pixels whose window is mostly wall
    assert use[car].sum() <= 10
    assert not use[155:265, 405:695].any()
    assert use[300:, :].all() and use[:, 800:].all()  # the wall away from both


def test_hole_without_observed_neighbours_gives_nothing():
    dm = np.full((60, 60), 8.0, np.float32)
    depth = np.zeros_like(dm)
    assert not colour_pixels(depth, dm, np.zeros(dm.shape, bool)).any()


def test_guard_band_and_model():
    dm = np.full((100, 1280), 10.0, np.float32)
    dm[:, :10] = 0  # off the model
    mask = np.zeros(dm.shape, bool)
    mask[50, 600] = True
    use = colour_pixels(dm.copy(), dm, mask, FusionParams(), guard_px=5)
    assert not use[:, :10].any()
    assert not use[50, 595:606].any() and use[50, 607] and use[50, 593]
    assert not colour_pixels(dm + 0.5, dm, mask).any()  # 0.5 m off the model: something the mask missed
    half = colour_pixels(dm[:, ::2].copy(), dm[:, ::2], mask[:, ::2], FusionParams(), guard_px=5)  # 640 wide
    assert not half[50, 297:304].any() and half[50, 304] and half[50, 296]  # 2.5 px rounded up to 3, not down to 2


def test_weights_at_the_angle_limits():
    import torch

    from parkingtwin.fusion import WeightParams, fusion_weights

    p = WeightParams()
    theta = torch.tensor([0.0, p.angle_full_deg, (p.angle_full_deg + p.angle_zero_deg) / 2, p.angle_zero_deg, 89.0])
    w = fusion_weights(torch.cos(torch.deg2rad(theta)), torch.zeros(5), torch.zeros(5), 1.0, p)
    assert torch.allclose(w[:2], torch.ones(2)) and abs(float(w[2]) - 0.5) < 1e-4
    assert (w[3:] == 0).all()  # exactly 0 from the limit on: such observations are not counted
    d = fusion_weights(torch.ones(2), torch.tensor([0.0, p.distance_m]), torch.zeros(2), 1.0, p)
    assert torch.allclose(d, torch.tensor([1.0, 0.5]))
    g = fusion_weights(
        torch.ones(2), torch.zeros(2), torch.tensor([p.gradient_m_per_px, p.gradient_m_per_px + 1]), 0.5, p
    )
    assert torch.allclose(g, torch.tensor([1.0, float(np.exp(-2.0))]) * 0.5**p.quality_power)


def test_image_quality_sharp_blurred_saturated():
    import cv2

    from parkingtwin.fusion import image_quality

    rng = np.random.default_rng(0)
    sharp = rng.integers(40, 215, (180, 320), dtype=np.uint8)
    blurred = cv2.GaussianBlur(sharp, (0, 0), 3)
    assert image_quality(sharp) > 0.9 > 0.2 > image_quality(blurred)
    saturated = sharp.copy()
    saturated[:, :160] = 255  # half the frame blown out
    assert image_quality(saturated) == 0.0


def test_lab_by_opencv_matches_kornia():
    import torch

    from parkingtwin.color import srgb_to_lab, srgb_to_lab_opencv

    rgb = np.random.default_rng(1).random((1001, 3)).astype(np.float32)  # not a multiple of the 16 rows
    ours = srgb_to_lab_opencv(rgb)
    ref = srgb_to_lab(torch.from_numpy(rgb)).numpy()
    assert ours.shape == (1001, 3) and np.abs(ours - ref).max() < 0.6 and np.abs(ours - ref).mean() < 0.15


def test_a_first_tier_view_replaces_the_second():
    import torch

    from parkingtwin.color import srgb_to_lab
    from parkingtwin.fusion import C, accumulate, channel_sums, resolve, resolve_tiers
    from parkingtwin.texels import TexelState

    red, blue = torch.tensor([[0.8, 0.1, 0.1]]), torch.tensor([[0.1, 0.2, 0.9]])
    acc = torch.zeros((C, 2))
    grazing = channel_sums(srgb_to_lab(red), red, torch.tensor([0.05]), fallback=torch.tensor([True]))
    accumulate(acc, torch.tensor([0]), grazing.T)
    rgb, state = resolve_tiers(acc)
    assert state.tolist() == [TexelState.FALLBACK, TexelState.PRIOR]
    assert torch.allclose(rgb[0], red[0], atol=2e-3) and not resolve(acc)[1].any()  # not the paper's: none there
    good = channel_sums(srgb_to_lab(blue), blue, torch.tensor([0.01]), fallback=torch.tensor([False]))
    accumulate(acc, torch.tensor([0]), good.T)
    rgb, state = resolve_tiers(acc)
    assert state[0] == TexelState.OBSERVED and torch.allclose(rgb[0], blue[0], atol=2e-3)  # however light its weight
    assert torch.equal(rgb, resolve(acc)[0])


def test_accumulating_adds_every_channel_of_either_tier_as_a_plain_index_add_does():
    """The fallback tier's channels are added only where an observation has weight there: the sums are those of
    adding every channel of every observation, repeats included, on either tier."""
    import torch

    from parkingtwin.color import srgb_to_lab
    from parkingtwin.fusion import C, accumulate, channel_sums

    g = torch.Generator().manual_seed(3)
    rgb, w = torch.rand((500, 3), generator=g), torch.rand(500, generator=g)
    w[::7] = 0.0
    sums = channel_sums(srgb_to_lab(rgb), rgb, w, fallback=torch.rand(500, generator=g) < 0.2)
    index = torch.randint(0, 40, (500,), generator=g)
    acc, plain = torch.rand((C, 40), generator=g), torch.zeros((C, 40))
    plain += acc
    accumulate(acc, index, sums.T)
    plain.index_add_(1, index, sums)
    assert torch.equal(acc, plain) and (sums[-4] > 0).any() and (sums[-4] == 0).any()


def test_sums_made_brighter_are_the_sums_of_the_brighter_colours():
    import torch

    from parkingtwin.color import srgb_to_lab
    from parkingtwin.fusion import CHANNELS, brighter, channel_sums
    from parkingtwin.selfcal import srgb_decode, srgb_encode

    g = torch.Generator().manual_seed(5)
    rgb = torch.rand((400, 3), generator=g) * 0.5 + 0.1  # mid-tones: L* above 8 at either exposure
    w = torch.rand(400, generator=g)
    fallback = torch.rand(400, generator=g) < 0.2
    index = torch.randint(0, 40, (400,), generator=g)

    def sums(colours: torch.Tensor) -> torch.Tensor:
        acc = torch.zeros((len(CHANNELS), 40), dtype=torch.float64)
        lab = srgb_to_lab(colours)
        acc.index_add_(1, index, channel_sums(lab, colours, w, fallback=fallback).double())
        return acc

    gain = 1.7
    lighter = torch.from_numpy(srgb_encode(srgb_decode(rgb.numpy()) * gain))
    want, got = sums(lighter), brighter(sums(rgb), gain)
    exact = [CHANNELS.index(c) for c in ("w", "w_L", "w_a", "w_b", "wg", "wg_L", "w_Y", "n", "w2", "w2_L", "w2_a",
                                         "w2_b")]
    scale = want.abs().amax(1, keepdim=True).clamp(min=1e-9)
    assert float(((got - want).abs() / scale)[exact].max()) < 2e-3
    srgb = [CHANNELS.index(c) for c in ("w_R", "w_G", "w_B")]
    assert float(((got - want).abs() / scale)[srgb].max()) < 0.03  # sRGB's curve taken as a power
    assert torch.equal(brighter(want, 1.0), want)

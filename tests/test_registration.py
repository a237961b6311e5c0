"""Registration of a frame's pose to the map's model (parkingtwin/registration.py) and the sim's drifting odometry
(parkingtwin/sim/odometry.py), on a tiny generated lot."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import shutil
import warnings

import numpy as np
import pytest

from parkingtwin.cli import main
from parkingtwin.datasets import open_dataset
from parkingtwin.params import Params, RegistrationParams
from parkingtwin.registration import MarkingLines, PoseTrack, Registration, RegistrationOutcome, register_frame
from parkingtwin.sim import generate
from parkingtwin.sim.odometry import Drift, drift_figures, drifting_poses
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.fuser import SampleIndex

P = RegistrationParams()


@pytest.fixture(scope="module")
def lot(tmp_path_factory):
    """(sequence folder, dataset, static raycaster, painted lines, store) of a tiny lot with exact poses."""
    out = tmp_path_factory.mktemp("reg") / "ds"
    generate("tiny", out, seed=7, frames=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store = build_geometry(out / "map.osm", out.parent / "s.zarr", Params())[0]
    lines = MarkingLines([np.asarray(s["polygon"]) for s in store.spaces()])
    return out, open_dataset(out), SampleIndex(store).rc, lines, store


def _moved(T: np.ndarray, dx: float, dy: float, dz: float, yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    out = T.copy()
    out[:3, :3] = Rz @ T[:3, :3]
    out[:3, 3] += (dx, dy, dz)
    return out


def _error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float, float]:
    """Horizontal and vertical error (m) and yaw error (deg)."""
    d = T[:3, 3] - T_true[:3, 3]
    yaw = np.degrees(np.arctan2(T[1, 2], T[0, 2]) - np.arctan2(T_true[1, 2], T_true[0, 2]))
    return float(np.linalg.norm(d[:2])), abs(float(d[2])), abs(float(yaw))


def test_a_drifted_pose_comes_back_to_the_map(lot):
    """A frame's own depth and colour (noise, parked cars) from a guess 12 cm, 6 cm and 0.8 deg off: the pose comes
    back to within a third of the horizontal error, and the height to the floor's."""
    _, ds, rc, lines, _ = lot
    for i in (2, 10, 17):
        fr = ds.frame(i)
        guess = _moved(fr.T_wc, 0.12, -0.08, 0.06, 0.8)
        reg = register_frame(fr.depth, ds.K, guess, rc, P, fr.rgb, lines)
        assert reg.outcome is RegistrationOutcome.CORRECTED, reg.figures()
        before, after = _error(guess, fr.T_wc), _error(reg.T_wc, fr.T_wc)
        assert after[0] < before[0] / 3, (i, before, after, reg.figures())
        assert after[1] < 0.02 and after[2] < 0.4, (i, after)
        assert reg.constrained >= 5 and reg.markings > 0 and reg.sigma_m > 0
        assert reg.casts > 1, reg.figures()  # far off: cast again from the pose reached


def test_the_markings_count_by_the_frame_not_the_subsample(lot):
    """However few of its line pixels a frame keeps (``max_marking_pixels``), the lines are used where the frame has
    enough of them: the threshold counts the frame's pixels, and the fit comes back as it does with all of them."""
    _, ds, rc, lines, _ = lot
    few = dataclasses.replace(P, max_marking_pixels=150)
    for i in (2, 10):
        fr = ds.frame(i)
        guess = _moved(fr.T_wc, 0.06, -0.05, 0.0, 0.3)
        reg, ref = (register_frame(fr.depth, ds.K, guess, rc, q, fr.rgb, lines) for q in (few, P))
        assert 0 < reg.markings <= 150 < ref.markings, (reg.figures(), ref.figures())
        assert _error(reg.T_wc, fr.T_wc)[0] < _error(guess, fr.T_wc)[0] / 2, reg.figures()


def test_a_pose_near_the_map_is_cast_once(lot):
    """A guess a few millimetres off (a tracked robot's next frame) is fitted with one cast of the model in the
    gates' iterations; the pose stays within a centimetre."""
    _, ds, rc, lines, _ = lot
    for i in (3, 11):
        fr = ds.frame(i)
        reg = register_frame(fr.depth, ds.K, _moved(fr.T_wc, 0.004, 0.003, 0.002, 0.03), rc, P, fr.rgb, lines)
        assert reg.outcome is RegistrationOutcome.CORRECTED, reg.figures()
        assert (reg.casts, reg.iterations) == (1, P.iterations), reg.figures()
        assert max(_error(reg.T_wc, fr.T_wc)[:2]) < 0.01, reg.figures()


def test_what_the_frame_does_not_constrain_keeps_the_guess(lot):
    """Depth of the floor alone (no colour to find lines in) says nothing about the position on it: the height is
    corrected, the horizontal offset stays as the guess had it."""
    _, ds, rc, _, _ = lot
    fr = ds.frame(5)
    model = rc.render(ds.K, fr.T_wc, 1)
    floor_only = np.where(np.abs(rc.face_plane[model["face"], 2]) > 0.9, model["depth"], 0).astype(np.float32)
    floor_only[model["face"] < 0] = 0
    guess = _moved(fr.T_wc, 0.1, 0.1, 0.05, 0.0)
    reg = register_frame(floor_only, ds.K, guess, rc, P)
    assert reg.outcome is RegistrationOutcome.CORRECTED and reg.constrained <= 4
    assert abs(reg.T_wc[2, 3] - fr.T_wc[2, 3]) < 0.005
    np.testing.assert_allclose(reg.T_wc[:2, 3], guess[:2, 3], atol=0.01)


def test_a_frame_without_usable_depth_is_refused_and_the_guess_stands(lot):
    _, ds, rc, lines, _ = lot
    fr = ds.frame(3)
    reg = register_frame(np.zeros_like(fr.depth), ds.K, fr.T_wc, rc, P, fr.rgb, lines)
    assert reg.outcome is RegistrationOutcome.TOO_FEW_PIXELS
    np.testing.assert_array_equal(reg.T_wc, fr.T_wc)
    with pytest.raises(ValueError, match="not the camera's"):
        register_frame(fr.depth[:-1], ds.K, fr.T_wc, rc, P)


def test_the_track_carries_the_correction_to_the_next_frame_and_weighs_the_fit(lot):
    """Frame by frame from an odometry 15 cm off: the track closes on the map within a few frames and the next
    frame's guess starts from the correction; a fit refused moves nothing."""
    _, ds, rc, lines, _ = lot
    track = PoseTrack(P)
    errors = []
    for i in range(1, 12):
        fr = ds.frame(i)
        odom = _moved(fr.T_wc, 0.15, 0.0, 0.0, 0.0)
        guess = track.guess(odom, P)
        T, _ = track.update(odom, guess, register_frame(fr.depth, ds.K, guess, rc, P, fr.rgb, lines), P)
        errors.append(_error(T, fr.T_wc)[0])
    assert errors[-1] < 0.05 < errors[0] + 0.05 and errors[-1] < errors[0], errors
    fr = ds.frame(12)
    odom = _moved(fr.T_wc, 0.15, 0.0, 0.0, 0.0)
    guess = track.guess(odom, P)
    assert _error(guess, fr.T_wc)[0] < 0.06  # the correction carried over
    refused = register_frame(np.zeros_like(fr.depth), ds.K, guess, rc, P)
    T, accepted = track.update(odom, guess, refused, P)
    assert not accepted
    np.testing.assert_allclose(T, guess)


def _fit(T_true: np.ndarray, rng: np.random.Generator, along: bool) -> Registration:
    """A registration that found ``T_true`` (4, 4) to 2 cm and 0.1 deg, blind along x unless ``along`` (an aisle
    whose walls are behind parked cars: only a painted line across it now and then fixes the position along it)."""
    T = _moved(T_true, *rng.normal(0, 0.02, 3), rng.normal(0, 0.1))
    info = np.diag([1.0, 1, 1, float(along), 1, 1])
    return Registration(T, RegistrationOutcome.CORRECTED, constrained=6 if along else 5, information=info)


def test_the_track_follows_a_steady_drift_without_lagging_behind_it():
    """Odometry that reads 3 % long down a 30 m aisle (a scale error), the position along it fixed one frame in 25:
    with the drift's rate tracked, the fused poses stay within a few centimetres in between; as a random walk only,
    the correction lags the drift by more."""
    errors = {}
    for sigma in (0.0, 0.01):
        p = dataclasses.replace(P, drift_rate_sigma=sigma)
        track, rng, end = PoseTrack(p), np.random.default_rng(0), []
        for k in range(600):  # 5 cm a frame
            T_true = _moved(np.eye(4), 0.05 * k, 0.0, 0.0, 0.0)
            odom = _moved(np.eye(4), 0.05 * k * 1.03, 0.0, 0.0, 0.0)
            guess = track.guess(odom, p)
            T, _ = track.update(odom, guess, _fit(T_true, rng, k % 25 == 0), p)
            end.append(abs(T[0, 3] - T_true[0, 3]))
        errors[sigma] = float(np.mean(end[-300:]))
    assert errors[0.01] < 0.02 and errors[0.01] < errors[0.0] / 2, errors


def test_reconstruct_registers_a_drifting_recording_to_the_map(lot, tmp_path):
    """The sequence's poses 18 cm and 0.5 deg off from the first frame on (a first pose given by hand): the
    positions reconstruct fused at close on the truth, and per frame the registration is reported."""
    seq, ds, _, _, _ = lot
    drifted = tmp_path / "drifted"
    shutil.copytree(seq, drifted)
    first = np.loadtxt(seq / "first_pose_osm.txt")
    n = len(ds)
    for k, name in enumerate(ds.names):
        T = _moved(ds.pose(k), 0.15, -0.1, 0.0, 0.5)
        np.savetxt(drifted / "pose" / f"{name}.txt", np.linalg.inv(first) @ T)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["reconstruct", str(drifted), "--store", str(tmp_path / "r.zarr"), "--json"]) == 0
    reg = json.loads(buf.getvalue().strip().splitlines()[-1])["registration"]
    assert set(reg["frames"]) == set(ds.names) and reg.get("corrected", 0) >= n - 2
    fused = np.array([reg["frames"][name]["xyz"] for name in ds.names])
    true = np.array([ds.pose(k)[:3, 3] for k in range(n)])
    odom = np.array([open_dataset(drifted).pose(k)[:3, 3] for k in range(n)])
    err_fused, err_odom = np.linalg.norm(fused - true, axis=1), np.linalg.norm(odom - true, axis=1)
    assert err_fused[-5:].mean() < err_odom[-5:].mean() / 3, (err_fused, err_odom)


def test_the_fuser_registers_unless_told_not_to(lot):
    """Off: the frame is fused at the pose given and nothing is reported; on: at the registered pose, reported."""
    from parkingtwin.tiles.cache import TileCache
    from parkingtwin.tiles.fuser import FrameFuser, FrameKnown

    _, ds, _, _, store = lot
    fr = ds.frame(6)
    odom = _moved(fr.T_wc, 0.1, 0.0, 0.0, 0.0)
    for enabled in (False, True):
        with TileCache(store, 64, "cpu") as cache:
            fuser = FrameFuser(store, cache, registration=dataclasses.replace(P, enabled=enabled))
            out = fuser.fuse("r", 0, fr.rgb, fr.depth, ds.K, odom, FrameKnown(0.0))
        if enabled:
            assert out["registration"]["outcome"] == "corrected"
            assert _error(out["T_wc"], fr.T_wc)[0] < 0.05
        else:
            assert out["registration"] is None
            np.testing.assert_array_equal(out["T_wc"], odom)


def test_a_frame_older_than_the_last_is_registered_but_moves_nothing_of_the_track(lot):
    """A robot's resend (its seq at or below the last fused) comes from metres back: taken as the next frame, the
    drift's rate would carry the correction over that distance twice, there and back (a live worker's tracks ran off
    the map so). It is fused at its own fit from the track's correction, and the track stays as it was."""
    from parkingtwin.tiles.cache import TileCache
    from parkingtwin.tiles.fuser import FrameFuser, FrameKnown

    _, ds, rc, lines, store = lot
    with TileCache(store, 64, "cpu") as cache:
        fuser = FrameFuser(store, cache, registration=P)
        for i in range(1, 12):
            fr = ds.frame(i)
            fuser.fuse("r", i, fr.rgb, fr.depth, ds.K, _moved(fr.T_wc, 0.01 * i, 0.0, 0.0, 0.0), FrameKnown(0.0))
        track = fuser.tracks["r"]
        kept = (track.C.copy(), track.rate.copy(), track.cov.copy(), track.last.copy(), track.frames)
        old = ds.frame(3)
        odom = _moved(old.T_wc, 0.03, 0.0, 0.0, 0.0)
        out = fuser.fuse("r", 3, old.rgb, old.depth, ds.K, odom, FrameKnown(0.0))
    fit = register_frame(old.depth, ds.K, kept[0] @ odom, rc, P, old.rgb, lines)  # from frame 11's correction
    assert out["registration"]["outcome"] == "corrected"
    np.testing.assert_allclose(out["T_wc"], fit.T_wc, atol=1e-9)
    for got, want in zip((track.C, track.rate, track.cov, track.last, track.frames), kept, strict=True):
        np.testing.assert_array_equal(got, want)


def test_between_registered_frames_the_odometry_carries_the_last_correction(lot):
    """``every_frames`` 3: frames 1, 4, 7 ... are registered; the others are fused at the odometry corrected as the
    last registered frame was, reported ``between``, and the track still closes on the map."""
    from parkingtwin.tiles.cache import TileCache
    from parkingtwin.tiles.fuser import FrameFuser, FrameKnown

    _, ds, _, _, store = lot
    p = dataclasses.replace(P, every_frames=3, drift_rate_sigma=0.0)  # no drift's rate moving the correction on
    with TileCache(store, 64, "cpu") as cache:
        fuser = FrameFuser(store, cache, registration=p)
        outs = []
        for i in range(1, 14):
            fr = ds.frame(i)
            odom = _moved(fr.T_wc, 0.15, 0.0, 0.0, 0.0)
            outs.append((fr, odom, fuser.fuse("r", i, fr.rgb, fr.depth, ds.K, odom, FrameKnown(0.0))))
    got = [o["registration"]["outcome"] for _, _, o in outs]
    assert [g == "between" for g in got] == [k % 3 != 0 for k in range(13)], got
    for (_, odom, out), (_, odom_before, before) in zip(outs[1:], outs[:-1], strict=True):
        if out["registration"]["outcome"] == "between":  # the correction the frame before was fused with
            np.testing.assert_allclose(out["T_wc"], before["T_wc"] @ np.linalg.inv(odom_before) @ odom, atol=1e-9)
    assert _error(outs[-1][2]["T_wc"], outs[-1][0].T_wc)[0] < 0.05


@pytest.mark.parametrize("drift", list(Drift))
def test_the_sims_odometry_drifts_with_the_distance_driven(drift):
    """Along a 100 m straight with one turn: the first pose exact, the same draw for the same seed, and the drift
    of each model in its documented range (none: none)."""
    from parkingtwin.camera import yaw_pose

    poses, xy = [], np.zeros(2)
    for k in range(2000):
        yaw = 0.0 if k < 1000 else np.pi / 2
        xy = xy + 0.05 * np.array([np.cos(yaw), np.sin(yaw)])
        poses.append(yaw_pose(xy.copy(), yaw, 1.5, 0.07))
    a = drifting_poses(poses, drift, np.random.default_rng(1))
    b = drifting_poses(poses, drift, np.random.default_rng(1))
    np.testing.assert_array_equal(a[0], poses[0])
    np.testing.assert_array_equal(a[-1], b[-1])
    f = drift_figures(poses, a)
    if drift is Drift.NONE:
        assert f["max_m"] == 0.0
    else:
        assert 0.02 < f["max_m"] < 6.0, f
        early = drift_figures(poses[:100], a[:100])["max_m"]
        assert early < f["max_m"], (early, f)

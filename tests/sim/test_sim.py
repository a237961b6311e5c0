"""The synthetic benchmark: the layout the paper's code reads, byte-for-byte determinism, and real difficulty."""

import hashlib
import importlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from parkingtwin.cli import main
from parkingtwin.sim import SimOptions, generate
from tests.conftest import ICPARK, LONDON


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "ds"
    return out, generate("tiny", out, seed=3)


def test_tiny_layout(tiny):
    out, s = tiny
    n = s["frames"]
    assert n == 40 and s["width"] == 320 and s["height"] == 180
    for sub in ("pose", "color", "depth", "gt/mask", "gt/vehicle", "gt/static"):
        assert len(list((out / sub).iterdir())) == n, sub
    K = np.load(out / "K_rectified.npz")
    assert int(K["W"]) == 320 and int(K["H"]) == 180 and K["K"].shape == (3, 3)
    first = np.loadtxt(out / "first_pose_osm.txt")
    pose0 = np.loadtxt(out / "pose" / "0000.txt")
    assert np.allclose(pose0, np.eye(4), atol=1e-6)
    # the world pose of frame i is first_pose_osm @ pose_i: the camera is 1.5 m up and looks level-ish forward
    T = first @ np.loadtxt(out / "pose" / f"{n - 1:04d}.txt")
    assert T[2, 3] == pytest.approx(1.5, abs=1e-6) and abs(T[2, 2]) < 0.2
    d = cv2.imread(str(out / "depth" / "0000.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and d.shape == (180, 320) and (d == 0).any() and d.max() <= 20_000
    m = cv2.imread(str(out / "gt" / "mask" / "0000.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(m)) <= {0, 255} and (m == 255).any()
    scene = json.loads((out / "gt" / "scene.json").read_text())
    assert scene["seed"] == 3 and scene["vehicles"] and scene["lamps"]
    assert len(list((out / "eval" / "pose").iterdir())) == s["eval_views"] > 0
    assert (out / "map.osm").exists() and (out / "contact_sheet.png").exists()


def test_gt_masks_agree_with_depth(tiny):
    out, _ = tiny
    # where the mask says vehicle, the static GT view differs from the frame (the vehicle is not in it)
    c = cv2.imread(str(out / "color" / "0000.png")).astype(float)
    st = cv2.imread(str(out / "gt" / "static" / "0000.png")).astype(float)
    m = cv2.imread(str(out / "gt" / "mask" / "0000.png"), cv2.IMREAD_UNCHANGED) > 0
    diff = np.abs(c - st).mean(2)
    assert diff[m].mean() > diff[~m].mean()


def test_each_vehicle_pixel_names_its_vehicle(tiny):
    """gt/vehicle holds, at every pixel of gt/mask, the id + 1 of a vehicle gt/scene.json lists, and 0 elsewhere;
    over the sequence more than one vehicle is seen."""
    out, s = tiny
    ids = {v["id"] for v in json.loads((out / "gt" / "scene.json").read_text())["vehicles"]}
    seen = set()
    for k in range(0, s["frames"], 5):
        v = cv2.imread(str(out / "gt" / "vehicle" / f"{k:04d}.png"), cv2.IMREAD_UNCHANGED)
        m = cv2.imread(str(out / "gt" / "mask" / f"{k:04d}.png"), cv2.IMREAD_UNCHANGED) > 0
        assert v.dtype == np.uint16 and np.array_equal(v > 0, m)
        seen |= {int(i) - 1 for i in np.unique(v[m])}
    assert seen <= ids and len(seen) > 1


def test_same_seed_same_bytes(tiny, tmp_path):
    out, _ = tiny
    again = tmp_path / "again"
    generate("tiny", again, seed=3)
    assert _digest(out) == _digest(again)
    other = tmp_path / "other"
    generate("tiny", other, seed=4, frames=5)
    assert _digest(other)["color/0000.png"] != _digest(out)["color/0000.png"]


@pytest.mark.slow
def test_demo_difficulty_is_real(tmp_path):
    # the demo preset at a quarter of its resolution: the statistics do not depend on the pixel count
    s = generate("demo", tmp_path / "demo", seed=0, options=SimOptions(width=320, height=180))
    assert s["frames"] == 600
    assert s["vehicle_share_mean"] >= 0.15
    assert s["vehicle_share_max"] >= 0.40
    assert s["exposure_span_ev"] >= 3.0
    assert s["depth_sigma_10m"] >= 0.05


@pytest.mark.parametrize("osm, extra", [(LONDON, ["--level", "0"]), (LONDON, ["--level", "1"]), (ICPARK, [])])
def test_real_maps(osm, extra, tmp_path, capsys):
    out = tmp_path / "ds"
    assert (
        main(["sim", "--preset", "tiny", "--osm", str(osm), *extra, "--frames", "4", "--out", str(out), "--json"]) == 0
    )
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in (
        "frames",
        "width",
        "height",
        "vehicle_share_mean",
        "vehicle_share_max",
        "exposure_span_ev",
        "depth_sigma_10m",
        "seconds",
    ):
        assert key in s
    assert s["frames"] == 4
    assert (out / "color" / "0003.png").exists()


def test_sim_bad_flags(tmp_path, capsys):
    assert main(["sim", "--preset", "huge", "--out", str(tmp_path / "x")]) == 2
    assert "unknown preset 'huge'" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--frames=1", "--frames=-3", "--frames=0", "--width=0", "--height=99999"])
def test_sim_numbers_are_checked(tmp_path, capsys, flag):
    from parkingtwin.cli import main

    assert main(["sim", "--preset", "tiny", "--out", str(tmp_path / "ds"), flag]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag.split("=")[0] in err[0] and "is outside" in err[0], err
    assert not (tmp_path / "ds").exists()  # nothing written


def test_a_preset_whose_map_is_missing_says_where_it_looks(tmp_path):
    """`sim --preset region` without the ICPARK map once exited 0 and rendered a generated lot instead; now it
    exits 2 naming the path it looked at and how to give it, and leaves the output folder alone."""
    import os
    import subprocess
    import sys

    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    run = subprocess.run([sys.executable, "-m", "parkingtwin.cli", "sim", "--preset", "region", "--frames", "2",
                          "--out", str(out)], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PARKINGTWIN_DATA": str(tmp_path / "nowhere")})
    assert run.returncode == 2, run.stderr
    assert str(tmp_path / "nowhere" / "ICPARK.osm") in run.stderr and "PARKINGTWIN_DATA" in run.stderr
    assert (out / "keep.txt").read_text() == "mine"


def _tum(seq: Path, path: Path, frames: int | None = None) -> None:
    """A sequence's true camera poses as a TUM trajectory file (what evo or a robot's logger writes)."""
    from scipy.spatial.transform import Rotation

    first = np.loadtxt(seq / "first_pose_osm.txt")
    names = sorted((p.stem for p in (seq / "gt" / "pose").glob("*.txt")), key=int)[:frames]
    rows = ["# timestamp tx ty tz qx qy qz qw"]
    for k, name in enumerate(names):
        T = first @ np.loadtxt(seq / "gt" / "pose" / f"{name}.txt")
        rows.append(" ".join(f"{v:.7f}" for v in [k / 30, *T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()]))
    path.write_text("\n".join(rows) + "\n")


def test_a_recorded_trajectory_is_followed(tiny, tmp_path, capsys):
    """``--trajectory``: the sim drives the poses it is given, so the same path gives the same frames; a malformed
    line and a path in another frame are refused naming the file."""
    seq, _ = tiny
    _tum(seq, tmp_path / "t.tum", frames=6)
    out = tmp_path / "followed"
    assert main(["sim", "--preset", "tiny", "--seed", "3", "--trajectory", str(tmp_path / "t.tum"), "--out", str(out),
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["frames"] == 6
    for name in ("0000", "0005"):
        a, b = (cv2.imread(str(d / "color" / f"{name}.png")).astype(int) for d in (seq, out))
        assert np.abs(a - b).mean() < 0.05, name
    bad = tmp_path / "bad.tum"
    bad.write_text((tmp_path / "t.tum").read_text() + "1.0 2.0 three 0 0 0 0 1\n")
    assert main(["sim", "--preset", "tiny", "--trajectory", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "bad.tum:8" in capsys.readouterr().err
    far = tmp_path / "far.tum"
    far.write_text("0 5000 5000 1.5 0 0 0 1\n1 5001 5000 1.5 0 0 0 1\n")
    assert main(["sim", "--preset", "tiny", "--trajectory", str(far), "--out", str(tmp_path / "y")]) == 2
    assert "off the floor" in capsys.readouterr().err


def test_drifting_odometry_is_written_and_the_truth_kept(tmp_path, capsys):
    """``--pose-noise wheel``: the written poses drift from gt/pose (the first exact), and the summary says how far."""
    out = tmp_path / "ds"
    assert main(["sim", "--preset", "tiny", "--frames", "12", "--pose-noise", "wheel", "--out", str(out),
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["pose_noise"] == "wheel" and s["drift"]["max_m"] > 0
    written, true = (np.loadtxt(out / d / "0011.txt") for d in ("pose", "gt/pose"))
    assert not np.allclose(written, true)
    assert np.allclose(*(np.loadtxt(out / d / "0000.txt") for d in ("pose", "gt/pose")))
    with pytest.raises(SystemExit) as exc:  # argparse's own exit: 2, naming the choices
        main(["sim", "--preset", "tiny", "--pose-noise", "lidar", "--out", str(tmp_path / "z")])
    assert exc.value.code == 2 and "vio" in capsys.readouterr().err


def test_frames_rendered_in_this_process_advance_the_bar_one_task_at_a_time():
    """Without a pool the tasks run as the progress loop asks for them (they once all ran before the bar was made,
    which then jumped from 0 to 100 %)."""
    from parkingtwin.sim.generate import _completed, _Local

    calls: list[int] = []
    results = _completed(_Local.__new__(_Local), [(calls.append, (k,)) for k in range(3)])
    assert calls == []
    next(results)
    assert calls == [0]
    list(results)
    assert calls == [0, 1, 2]


def test_a_size_that_is_no_camera_is_refused_before_anything_is_written(tmp_path, capsys):
    """3772 x 36 at the sim's 90 deg horizontal field: a vertical field under 1 deg. It was rendered, then refused by
    the reader (the demo exited 1); now exit 2 naming the flags, and the folder given is not touched."""
    from parkingtwin.cli import main

    out = tmp_path / "seq"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["sim", "--preset", "tiny", "--width", "3772", "--height", "36", "--frames", "4",
                 "--out", str(out)]) == 2
    assert "--width/--height" in capsys.readouterr().err and (out / "keep.txt").read_text() == "mine"


def test_a_sequence_still_being_written_is_refused_until_it_is_whole(tmp_path, capsys, monkeypatch):
    """A sim stopped after its frames (here: failing at the contact sheet) leaves its WRITING marker: reconstruct
    refuses the folder with exit code 2 instead of fusing the frames there are; a whole sequence has no marker."""
    gen = importlib.import_module("parkingtwin.sim.generate")  # the module, not the function the package exports
    out = tmp_path / "ds"

    def stopped(*_args, **_kw):
        raise RuntimeError("stopped")

    monkeypatch.setattr(gen, "contact_sheet", stopped)
    with pytest.raises(RuntimeError, match="stopped"):
        gen.generate("tiny", out, seed=2, frames=3)
    assert (out / "color" / "0002.png").exists() and (out / "WRITING").exists()
    capsys.readouterr()
    assert main(["reconstruct", str(out), "--store", str(tmp_path / "s.zarr"), "--json"]) == 2
    err = capsys.readouterr().err
    assert "still being written" in err and "parkingtwin sim" in err, err
    monkeypatch.undo()
    gen.generate("tiny", out, seed=2, frames=3)
    assert not (out / "WRITING").exists() and (out / "summary.json").exists()

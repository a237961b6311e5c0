"""Dataset poses: the ICPARK composition, and the wheeled-robot options (fixed camera height, level camera)."""

import cv2
import numpy as np

from parkingtwin.datasets import IcparkDataset, wheeled_pose


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    R = {"x": [[1, 0, 0], [0, c, -s], [0, s, c]], "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]
    T = np.eye(4)
    T[:3, :3] = R
    return T


LEVEL_NORTH = np.eye(4)  # an OpenCV camera looking along world +y, image y down, 1.5 m up
LEVEL_NORTH[:3, :3] = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
LEVEL_NORTH[:3, 3] = (4.0, 5.0, 1.5)


def test_level_removes_roll_and_pitch_and_keeps_heading():
    tilted = LEVEL_NORTH @ _rot("x", 7.0) @ _rot("z", 4.0)  # pitch and roll in the camera frame
    tilted[2, 3] = 1.62  # and a bounce
    T = wheeled_pose(tilted, camera_height_m=1.5, level=True)
    assert np.allclose(T, LEVEL_NORTH, atol=1e-9)
    turned = _rot("z", 30.0) @ LEVEL_NORTH  # a level camera turned 30 deg left stays as it is
    assert np.allclose(wheeled_pose(turned, level=True), turned, atol=1e-9)
    assert np.allclose(wheeled_pose(tilted), tilted)  # both options off: untouched


def test_icpark_dataset_applies_the_options(tmp_path):
    (tmp_path / "pose").mkdir()
    np.savez(tmp_path / "K_rectified.npz", K=np.array([[100.0, 0, 31.5], [0, 100.0, 17.5], [0, 0, 1]]), W=64, H=36)
    np.savetxt(tmp_path / "first_pose_osm.txt", LEVEL_NORTH)
    np.savetxt(tmp_path / "pose" / "0000.txt", np.eye(4))
    np.savetxt(tmp_path / "pose" / "0001.txt", _rot("x", 5.0))  # the camera pitched by 5 deg
    for folder, img in (("color", np.zeros((36, 64, 3), np.uint8)), ("depth", np.zeros((36, 64), np.uint16))):
        (tmp_path / folder).mkdir()
        for name in ("0000", "0001"):
            cv2.imwrite(str(tmp_path / folder / f"{name}.png"), img)
    raw = IcparkDataset(tmp_path)
    assert np.allclose(raw.pose(1), LEVEL_NORTH @ _rot("x", 5.0))  # first_pose_osm @ pose_i
    fixed = IcparkDataset(tmp_path, camera_height_m=1.4, level=True)
    expect = LEVEL_NORTH.copy()
    expect[2, 3] = 1.4
    assert np.allclose(fixed.pose(1), expect, atol=1e-9)


def test_level_keeps_the_mounts_pitch_and_removes_only_the_drift(tmp_path):
    # a camera mounted 8 deg down; odometry adds 0-3 deg of roll and pitch drift after the first frame
    mount = _rot("x", -8.0)
    drift = [np.eye(4), _rot("x", 2.0) @ _rot("z", 1.0), _rot("x", -3.0), _rot("z", -2.5) @ _rot("x", 1.5)]
    (tmp_path / "pose").mkdir()
    np.savez(tmp_path / "K_rectified.npz", K=np.array([[100.0, 0, 31.5], [0, 100.0, 17.5], [0, 0, 1]]), W=64, H=36)
    np.savetxt(tmp_path / "first_pose_osm.txt", LEVEL_NORTH @ mount)
    for folder in ("color", "depth"):
        (tmp_path / folder).mkdir()
    for k, d in enumerate(drift):
        turn = mount.T @ _rot("y", 10.0 * k) @ mount  # the robot turns about the world vertical
        np.savetxt(tmp_path / "pose" / f"{k:04d}.txt", turn @ d)
        cv2.imwrite(str(tmp_path / "color" / f"{k:04d}.png"), np.zeros((36, 64, 3), np.uint8))
        cv2.imwrite(str(tmp_path / "depth" / f"{k:04d}.png"), np.zeros((36, 64), np.uint16))
    ds = IcparkDataset(tmp_path, level=True)
    for k in range(len(drift)):
        T = ds.pose(k)
        down = np.degrees(np.arcsin(-T[2, 2]))  # the optical axis' angle below the horizon
        assert abs(down - 8.0) < 1e-6, (k, down)
        assert abs(T[:3, 0] @ np.array([0, 0, 1.0])) < 1e-9  # no roll: the image's x axis stays horizontal
    assert np.allclose(ds.pose(0), ds.raw_pose(0), atol=1e-9)  # the first frame defines the mount

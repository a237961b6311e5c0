"""A recording's camera poses: each colour/depth pair's camera-to-world from the tf tree (or the odometry topic) at
its stamp, colour-from-depth where depth is in another frame, the world the options place them in, and the exposure
the driver reported for each kept frame. :class:`PairPoses` is the part of ``BagDataset`` that works them out once
the recording is indexed."""

from __future__ import annotations

import numpy as np

from parkingtwin.datasets import check_pose
from parkingtwin.errors import InputError
from parkingtwin.photometric import Photometric

from .exposure import exposures_at
from .tf import TransformMissing

__all__ = ["PairPoses"]


class PairPoses:
    """For a reader that sets ``root``, ``options`` (BagOptions), ``topics``, ``use_photometric``, ``_index`` (the
    recording's index: tf, info, depth_info, exposure, skipped) and the paired ``_colour`` / ``_depth`` lists."""

    def _fixed_frame(self, camera_frame: str) -> str:
        tf, o = self._index.tf, self.options
        if o.fixed_frame:
            return o.fixed_frame.lstrip("/")
        frames = tf.frames()
        return next((f for f in ("map", "odom") if f in frames), tf.root(camera_frame))

    def _poses(self, stamps: np.ndarray) -> None:
        """Each pair's camera-to-world (4, 4) and, for depth in another frame, colour-from-depth; pairs the tf tree
        does not cover at their stamp are left out, counted."""
        idx = self._index
        cam = self._colour[0][1] if self._colour else ""
        fixed = self._fixed_frame(cam)
        self.camera_frame, self.fixed_frame = cam, fixed
        try:
            T, ok = self._lookup(fixed, cam, stamps)
            T_cd = self._depth_transforms(stamps)
        except TransformMissing as exc:
            raise InputError(self.root, str(exc), "record /tf and /tf_static (or name the odometry topic with "
                             "--odom-topic), or say which frame poses are in with --fixed-frame") from None
        if not idx.tf.moves(fixed, cam):
            chain = " -> ".join(reversed(idx.tf.chain(cam)))
            raise InputError(
                self.root,
                f"the camera never moves in {fixed!r}: the tf tree holds only static transforms "
                f"({chain}), no robot motion",
                "record /tf with the robot's odom -> base_link, or name its nav_msgs/Odometry topic with --odom-topic",
            )
        if T_cd is not None:
            ok &= T_cd[1]
        idx.skipped["no transform at the image's stamp"] = int((~ok).sum())
        keep = np.flatnonzero(ok)
        if len(keep) == 0:
            raise InputError(self.root, f"no frame has a pose: the transform {fixed!r} -> {cam!r} is never known at an "
                             f"image's stamp ({', '.join(f'{v} {k}' for k, v in idx.skipped.items() if v)})",
                             "check that /tf (or the odometry topic) covers the images' time span")
        self._colour, self._depth = [self._colour[k] for k in keep], [self._depth[k] for k in keep]
        self._T_cd = T_cd[0][keep] if T_cd is not None else None
        self.names = [str(c[0]) for c in self._colour]
        self._T = self._world(T[keep])
        self.K = idx.info.K
        self.photometric = self._driver_exposure(stamps[keep])

    def _driver_exposure(self, stamps: np.ndarray) -> Photometric | None:
        """The exposure the driver reported for each frame (:mod:`parkingtwin.bags.exposure`), where it did and the
        reader undoes it (``photometric``); the other frames are self-calibrated."""
        if not self.use_photometric or not self._index.exposure:
            return None
        ev = exposures_at(stamps, self._index.exposure, int(self.options.tolerance_ms * 1e6))
        known = {name: float(e) for name, e in zip(self.names, ev, strict=True) if np.isfinite(e) and abs(e) <= 20}
        return Photometric(known) if known else None

    def _lookup(self, fixed: str, cam: str, stamps: np.ndarray):
        frames = {c[1] for c in self._colour}
        if len(frames) > 1:
            raise InputError(
                f"{self.root}:{self.topics['colour']}", f"colour images in several frames ({sorted(frames)})"
            )
        return self._index.tf.lookup(fixed, cam, stamps)

    def _depth_transforms(self, stamps: np.ndarray):
        """(N, 4, 4) colour-from-depth and (N,) covered, or None when depth is registered to the colour camera."""
        cam, dep = self._colour[0][1], self._depth[0][1]
        if not dep or dep == cam:
            return None
        if self._index.depth_info is None:
            raise InputError(
                f"{self.root}:{self.topics['depth']}",
                f"depth is in frame {dep!r}, colour in {cam!r}, and "
                "the recording has no depth CameraInfo to register it with",
                "record the depth camera's camera_info, or the depth registered to the colour camera",
            )
        return self._index.tf.lookup(cam, dep, stamps)

    def _world(self, T_fc: np.ndarray) -> np.ndarray:
        o = self.options
        if o.first_pose_world is not None:
            first = check_pose(np.reshape(o.first_pose_world, (4, 4)), "--first-pose")
            W = first @ np.linalg.inv(T_fc[0])
        elif o.world_from_odom is not None:
            W = check_pose(np.reshape(o.world_from_odom, (4, 4)), "--world-from-odom")
        else:
            W = np.eye(4)
        return W @ T_fc

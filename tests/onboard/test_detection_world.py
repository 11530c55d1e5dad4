"""detection.camera_to_world (plain floats, per frame) against the numpy frame helpers."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.course import Camera
from onboard.detection import body_to_ned, camera_to_body, camera_to_world


@pytest.mark.parametrize("mount_rpy_deg", [(0.0, 0.0, 0.0), (3.0, -12.0, 5.0)])
def test_camera_to_world_equals_the_numpy_helpers(mount_rpy_deg) -> None:
    cam = Camera(mount_xyz_m=(0.1, -0.02, 0.05), mount_rpy_deg=mount_rpy_deg)
    rng = np.random.default_rng(0)
    for _ in range(300):
        centres = rng.uniform(-5, 5, (int(rng.integers(1, 4)), 3)) + np.array([0, 0, 8.0])
        pos = rng.uniform(-20, 20, 3)
        yaw, roll, pitch = rng.uniform(-np.pi, np.pi), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)
        rel = body_to_ned(camera_to_body(centres, cam), yaw, roll, pitch)
        got = camera_to_world(list(centres), cam, pos, yaw, roll, pitch)
        assert len(got) == len(centres)
        for (z, r), want_rel in zip(got, rel, strict=True):
            np.testing.assert_allclose(z, pos + want_rel, rtol=0, atol=1e-12)
            assert r == pytest.approx(float(np.linalg.norm(want_rel)), rel=1e-13)

"""The observation's range scan: distances to walls and obstacles from the robot's surface."""

from __future__ import annotations

import numpy as np

from dilong_env.range_scan import RangeScanner


def test_ranges_to_walls_and_a_box() -> None:
    box = np.array([[6.0, 4.0], [7.0, 4.0], [7.0, 6.0], [6.0, 6.0]])
    scan = RangeScanner([box], (10.0, 10.0), n_rays=4, max_range=5.0, resolution=0.05, robot_radius=0.3)
    r = scan.scan(np.array([4.0, 5.0]))
    # rays: +x (box face at 6 m), +y (down: the wall at y = 10), -x (wall at x = 0), -y (wall at y = 0)
    np.testing.assert_allclose(r, [2.0 - 0.3, 5.0 - 0.3, 4.0 - 0.3, 5.0 - 0.3], atol=0.06)


def test_heading_rotates_the_rays_and_range_caps() -> None:
    scan = RangeScanner([], (10.0, 10.0), n_rays=4, max_range=2.0, resolution=0.05, robot_radius=0.3)
    pos = np.array([1.0, 5.0])
    np.testing.assert_allclose(scan.scan(pos), [2.0, 2.0, 0.7, 2.0], atol=0.06)
    # heading pi/2 (down): ray 0 points +y, ray 1 -x (the near wall), ray 2 -y, ray 3 +x
    np.testing.assert_allclose(scan.scan(pos, heading=np.pi / 2), [2.0, 0.7, 2.0, 2.0], atol=0.06)


def test_no_rays_gives_empty_scan() -> None:
    assert RangeScanner([], (5.0, 5.0), n_rays=0).scan(np.array([1.0, 1.0])).shape == (0,)

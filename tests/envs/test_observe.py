"""torchprobe.envs.observe: the candidate lanes' points."""
import numpy as np


def test_points_along_a_straight_lane_equal_the_lane_s_own():
    # the vectorised path of candidate_lanes against highway-env's StraightLane.position, bit for bit
    from highway_env.road.lane import CircularLane, StraightLane

    from torchprobe.envs.observe import _points_along

    lane = StraightLane([3.0, 1.5], [120.0, 9.0], width=4.0)
    for s0 in (-7.3, 0.0, 12.25, 400.0):
        want = np.array([lane.position(s0 + k * 4.0, 0.0) for k in range(12)])
        assert np.array_equal(_points_along(lane, s0, 12, 4.0), want)
    arc = CircularLane([0.0, 0.0], 20.0, 0.0, 1.5)  # not straight: the lane's own positions
    assert np.array_equal(np.array(_points_along(arc, 2.0, 5, 3.0)),
                          np.array([arc.position(2.0 + k * 3.0, 0.0) for k in range(5)]))

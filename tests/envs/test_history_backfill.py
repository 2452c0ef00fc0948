"""HistoryBuffer.backfill: the agents' first state run backwards at constant velocity."""
import numpy as np

from torchprobe.envs import make_env
from torchprobe.envs.observe import HistoryBuffer


def test_backfill_is_constant_velocity_before_the_first_entry():
    env = make_env("A.1")
    env.reset(seed=0)
    u = env.unwrapped
    buf = HistoryBuffer(3, 5)
    buf.record_env(u)
    before, mask_before, _ = buf.arrays()
    assert mask_before[:, -1].all() and not mask_before[:, :-1].any()
    buf.backfill(0.1)
    hist, mask, _ = buf.arrays()
    assert mask.all()
    np.testing.assert_array_equal(hist[:, -1], before[:, -1])  # the observed entry is untouched
    for i in range(3):
        x, y, th, v = before[i, -1]
        for j in range(5):
            back = (4 - j) * 0.1
            np.testing.assert_allclose(hist[i, j], [x - v * np.cos(th) * back, y - v * np.sin(th) * back, th, v],
                                       atol=1e-12)
    env.close()


def test_backfill_leaves_empty_slots_empty():
    env = make_env("B.1")  # two agents, three slots
    env.reset(seed=0)
    buf = HistoryBuffer(3, 4)
    buf.record_env(env.unwrapped)
    buf.backfill(0.1)
    _, mask, occupied = buf.arrays()
    assert occupied.tolist() == [True, True, False]
    assert mask[:2].all() and not mask[2].any()
    env.close()

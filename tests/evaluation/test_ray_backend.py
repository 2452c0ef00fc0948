"""The Ray backend: a local 2-CPU Ray on 127.0.0.1 gives the local backend's rows."""
import pytest

ray = pytest.importorskip("ray", reason="the Ray backend needs the optional extra: pip install 'torchprobe[ray]'")

from torchprobe.evaluation.config import load_eval_config  # noqa: E402
from torchprobe.evaluation.evaluate import run_evaluation, strip_timing  # noqa: E402
from torchprobe.evaluation.ray_backend import RayBackend, start_local_ray  # noqa: E402
from torchprobe.evaluation.store import episode_key  # noqa: E402

TINY = ["episodes=2", "planners=[no_probing,probing]", "max_steps=4", "planner.iterations=3", "batch_size=1"]


@pytest.fixture(scope="module")
def local_ray():
    """A private local Ray (2 CPUs, loopback only), shut down however the tests end."""
    if ray.is_initialized():
        ray.shutdown()
    start_local_ray(2)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_local_ray_binds_to_loopback(local_ray):
    ctx = ray.get_runtime_context()
    assert ray.util.get_node_ip_address() == "127.0.0.1"
    assert ctx.gcs_address.startswith("127.0.0.1:")
    assert ray.cluster_resources()["CPU"] == 2


def test_ray_rows_equal_the_local_backend(local_ray, tmp_path):
    local = run_evaluation(load_eval_config(None, TINY + ["workers=1"]), tmp_path / "local", progress=False)
    cfg = load_eval_config(None, TINY + ["backend=ray", "workers=2"])
    remote = run_evaluation(cfg, tmp_path / "ray", progress=False)
    assert remote.episodes_run == 4 and len(remote.rows) == 4
    assert ({episode_key(r): strip_timing(r) for r in remote.rows}
            == {episode_key(r): strip_timing(r) for r in local.rows})
    assert ray.is_initialized()  # a Ray we did not start is left running
    # resuming the finished folder on the other backend runs nothing
    again = run_evaluation(load_eval_config(None, TINY + ["workers=1"]), tmp_path / "ray", progress=False)
    assert again.episodes_run == 0


def test_backend_starts_and_shuts_down_its_own_ray():
    if ray.is_initialized():
        ray.shutdown()
    backend = RayBackend(load_eval_config(None, ["backend=ray", "workers=1"]))
    try:
        assert ray.is_initialized() and ray.util.get_node_ip_address() == "127.0.0.1"
        assert backend.limit == 2
    finally:
        backend.close()
    assert not ray.is_initialized()

"""Test-wide settings: one torch thread (small ops get ~100x slower with 2 threads on a busy 2-core box),
offline hub, and a software GL backend for LIBERO."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread() -> None:
    """Keep torch on one intra-op thread for the whole session."""
    torch.set_num_threads(1)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (``scripts/run_tests.sh`` runs ``-n 2 --dist loadgroup``) every test file stays on one
    worker, so its module fixtures are built once and its fixed ports never meet. Tests marked ``serial`` (a local
    Ray cluster, real-time loopbacks) run afterwards in one process with the machine to themselves."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))

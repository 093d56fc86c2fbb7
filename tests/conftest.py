"""Every test process (pytest-xdist's two workers and the stage scripts the tests start) runs torch with one
intra-op thread: two workers on two cores with two threads each spin-wait on each other (a CartPole run took 14x
longer with 2 threads than with 1 on a loaded 2-core VM). Tests that need more threads set them themselves.

The test files run slowest first (pytest.ini: --dist loadfile --no-loadscope-reorder keeps this order): a worker
takes the next file when it is nearly done with its own, so the long pipeline fixtures start at once, side by side,
and the quick files fill the gaps; xdist's default order (most tests first) left a long fixture for the end."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # read by torch at import, inherited by every subprocess
os.environ.setdefault("MKL_NUM_THREADS", "1")

# measured with --durations=0 on the 2-core VM (docs/usage.md): files whose module fixtures run real pipelines
SLOWEST_FIRST = ("test_replicates.py", "test_pipeline_driver.py", "test_pipeline_submitit.py", "test_controls.py",
                 "test_pipeline_e2e.py", "test_preregistration.py", "test_distributed.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order

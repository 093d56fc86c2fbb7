"""Every test process (pytest-xdist's two workers and the stage scripts the tests start) runs torch with one
intra-op thread: two workers on two cores with two threads each spin-wait on each other (a CartPole run took 14x
longer with 2 threads than with 1 on a loaded 2-core VM). Tests that need more threads set them themselves."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # read by torch at import, inherited by every subprocess
os.environ.setdefault("MKL_NUM_THREADS", "1")

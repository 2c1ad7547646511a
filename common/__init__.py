"""The floor every other part stands on: road network, simulation, the modular stack (decision, planning,
control), demonstrations, recording, models and the wire. It imports nothing from ``moddec.actor``,
``moddec.learner`` or the command line (tests/test_layers.py).

Importing it limits the BLAS libraries (numpy's and scipy's OpenBLAS, or MKL) to one thread each, loaded
before or after: their matrices here are small (the speed QP's KKT systems, tens of rows), so extra
threads only spin against the simulation for the cores (an evaluation ran 35 % slower with both
cores busy), and a threaded kernel's sums depend on the thread count, so the same seed would give
different episodes (by 1e-13 at first, then chaotically) on machines with different core counts.
"""
import os
import sys

for _blas in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # numpy's BLAS, OpenBLAS or MKL: libraries loaded
    os.environ[_blas] = "1"                                  # from now on read it once, when they load
if "numpy" in sys.modules or "scipy" in sys.modules:  # those already loaded are limited in place
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")

"""Importing ``moddec.common`` leaves every BLAS library at one thread, whether numpy and scipy were
loaded before it or after it: the same seed must give the same episode on any core count (a threaded
kernel's sums depend on the thread count). Each case runs in a fresh interpreter, where import order
is real."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = """
import json
{first}
from threadpoolctl import threadpool_info
import moddec.common
import numpy, scipy.linalg
scipy.linalg.lu_factor(numpy.eye(3))   # scipy's own OpenBLAS is loaded by now
print(json.dumps([(p["internal_api"], p["filepath"], p["num_threads"]) for p in threadpool_info()
                  if p["user_api"] == "blas"]))
"""


@pytest.mark.parametrize("first", ["", "import numpy, scipy.linalg"], ids=["common-first", "numpy-first"])
def test_importing_common_limits_every_blas_pool_to_one_thread(first):
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", PROBE.format(first=first)], env=env, capture_output=True,
                         text=True, check=True).stdout
    pools = json.loads(out.strip().splitlines()[-1])
    assert pools, "threadpoolctl found no BLAS library"
    assert [threads for _, _, threads in pools] == [1] * len(pools), pools

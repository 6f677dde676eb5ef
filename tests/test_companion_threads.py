"""The companion keeps numpy's BLAS to one thread unless told otherwise (companion/__init__.py)."""
import json
import os
import subprocess
import sys

import pytest

PROBE = ("import os, json, companion, numpy; "
         "print(json.dumps({k: os.environ.get(k) for k in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS')}))")


def _probe(env):
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_companion_first_limits_blas_to_one_thread():
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    assert _probe(env) == {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def test_a_thread_count_the_user_set_is_kept():
    env = dict(os.environ, OPENBLAS_NUM_THREADS="2", OMP_NUM_THREADS="3")
    assert _probe(env) == {"OPENBLAS_NUM_THREADS": "2", "OMP_NUM_THREADS": "3"}


BLAS_PROBE = """
import ctypes, companion.cli, numpy
so = [p for p in open("/proc/self/maps").read().split() if "openblas" in p and p.endswith(".so")]
lib = ctypes.CDLL(so[0]) if so else None
names = ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_", "openblas_get_num_threads")
get = next((getattr(lib, n) for n in names if lib is not None and hasattr(lib, n)), None)
print(get() if get is not None else "unknown")
"""


def test_numpy_sees_one_blas_thread_through_the_companion_command():
    """The `companion` console script imports companion.cli first: numpy's OpenBLAS then runs one
    thread (without it, two on this 2-core machine)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", BLAS_PROBE], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    got = out.stdout.strip().splitlines()[-1]
    if got == "unknown":
        pytest.skip("this numpy's OpenBLAS does not export its thread count")
    assert got == "1"

"""The companion-computer app (see README.md).

Importing it first (the `companion` command does) keeps numpy's BLAS and OpenMP to one thread
unless the environment says otherwise: every product the companion computes is small (a plan's
solves, the warm start's 64-wide layers), and a multi-threaded BLAS makes each one wait for its
worker threads whenever the flight loop, the link or anything else keeps the other cores busy
(the warm start's encoding of a 30-point leg: 0.56 ms on one thread, 15.7 ms on two threads of
this 2-core machine under load). It must be set before numpy is imported to take effect.
"""
import os as _os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

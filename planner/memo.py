"""Results shared within one plan: a pure function of numpy arrays wrapped by `memo` computes
each distinct call once inside a `scope()` (plan_leg opens one per call: the learned start's
features and plan_leg's own split then cut the same leg once), and is a plain call outside.
Nothing is kept across plans (a re-plan meets new waypoints; a benchmark repeating one leg must
not be timed from a cache). Per thread: the companion plans in its re-plan threads too."""
from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np

_local = threading.local()


@contextmanager
def scope():
    """Share memo results until the block ends (a nested scope joins the outer one)."""
    if getattr(_local, "cache", None) is not None:
        yield
        return
    _local.cache = {}
    try:
        yield
    finally:
        _local.cache = None


def _key(a):
    return (a.shape, a.dtype.str, a.tobytes()) if isinstance(a, np.ndarray) else a


def memo(fn):
    """fn(arrays and hashables...) computed once per distinct arguments inside a scope. Its
    arrays are then read-only (a caller that wrote into one would change the next result)."""
    def wrapped(*args):
        cache = getattr(_local, "cache", None)
        if cache is None:
            return fn(*args)
        k = (fn,) + tuple(_key(a) for a in args)
        out = cache.get(k)
        if out is None:
            out = fn(*args)
            for a in (out if isinstance(out, tuple) else (out,)):
                if isinstance(a, np.ndarray):
                    a.setflags(write=False)
            cache[k] = out
        return out
    wrapped.__wrapped__ = fn
    wrapped.__doc__ = fn.__doc__
    wrapped.__name__ = fn.__name__
    return wrapped

"""A last-few-results cache for pure functions of numpy arrays (keyed by their bytes)."""
from __future__ import annotations

import threading

import numpy as np


def memo(fn):
    """fn(arrays and hashables...) with its last few results kept, keyed by the arrays' bytes: the
    learned start's features (leg_pieces) and plan_leg's own split then cut the same leg once.
    The kept arrays are read-only (a caller that wrote into one would change the next result)."""
    cache, lock = {}, threading.Lock()   # plan_leg runs in the companion's re-plan threads too

    def key(a):
        return (a.shape, a.tobytes()) if isinstance(a, np.ndarray) else a

    def wrapped(*args):
        k = tuple(key(a) for a in args)
        with lock:
            out = cache.get(k)
        if out is None:
            out = fn(*args)
            for a in out:
                if isinstance(a, np.ndarray):
                    a.setflags(write=False)
            with lock:
                if len(cache) >= 4:
                    cache.pop(next(iter(cache)))
                cache[k] = out
        return out
    wrapped.__wrapped__ = fn
    return wrapped

"""planner.memo: one plan's figures shared inside plan_leg's scope, nothing kept across plans."""
import threading

import numpy as np
import pytest

import planner
from planner import memo, timeopt, warmstart


def test_memo_shares_inside_a_scope_only_and_hands_out_read_only_arrays():
    calls = []

    @memo.memo
    def f(a, k):
        calls.append(k)
        return a * k, float(a.sum())

    a = np.arange(4.0)
    f(a, 2)
    f(a, 2)
    assert len(calls) == 2          # no scope: a plain call
    with memo.scope():
        x1, _ = f(a, 2)
        x2, _ = f(a.copy(), 2)      # equal contents: the same result
        f(a, 3)
        with memo.scope():          # nested: joins the outer scope
            f(a, 3)
        with pytest.raises(ValueError):
            x1[0] = 1.0
    assert x1 is x2 and calls == [2, 2, 2, 3]
    f(a, 2)
    assert calls[-1] == 2 and len(calls) == 5   # forgotten after the scope

    seen = []
    with memo.scope():
        f(a, 4)
        t = threading.Thread(target=lambda: seen.append(f(a, 4)))   # another thread has no scope
        t.start()
        t.join()
    assert calls[-2:] == [4, 4] and seen


def test_plan_leg_cuts_a_leg_once_for_the_learned_start_and_its_own_split(monkeypatch):
    """The learned start's features (leg_pieces) and plan_leg's split meet the same leg: one
    piece split and one corner profile per plan, and the same plan as without the sharing."""
    counts = {"pieces": 0, "profile": 0}
    pieces, profile = timeopt._pieces.__wrapped__, warmstart.corner_profile.__wrapped__

    def count(name, fn):
        def inner(*a):
            counts[name] += 1
            return fn(*a)
        return inner
    w = np.array([[0, 0, -10], [40, 0, -10], [40, 30, -12], [0, 30, -10], [0, 60, -10.0]])
    ref = planner.plan_leg(w, start="learned", max_iter=3)
    monkeypatch.setattr(timeopt, "_pieces", memo.memo(count("pieces", pieces)))
    monkeypatch.setattr(warmstart, "corner_profile", memo.memo(count("profile", profile)))
    tr = planner.plan_leg(w, start="learned", max_iter=3)
    assert tr.report.start == "learned" and counts == {"pieces": 1, "profile": 1}
    assert np.array_equal(tr.durations, ref.durations) and np.array_equal(tr.coefficients, ref.coefficients)
    planner.plan_leg(w, start="learned", max_iter=3)
    assert counts == {"pieces": 2, "profile": 2}   # a new plan computes them again

"""An AND of two chain atoms open at both ends (perform's one-sided atoms, ``_* ... $one0 ... _*
AND action.left_arm: _* still+ @$one0 _*``) joined as arrays (``CompiledQuery._open_pair``)
gives exactly what the general join gives: the same results, scores, elements and order
through ``search`` and ``motion_best``, on random databases and random such queries."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.engine import MAX_LIMIT
from index.query import evaluate
from keys.errors import MotionkeysError

import test_engine as engine_tests  # noqa: E402  (its golden databases and alphabets)

ALPH = engine_tests.ALPH
KEYS = engine_tests.KEYS


@pytest.fixture(scope="module")
def databases(tmp_path_factory):
    out = engine_tests.seeded_databases(tmp_path_factory, ((21, 25, 0.7), (22, 40, 0.4), (23, 60, 0.85)), "op")
    yield out
    for idx, _ in out:
        idx.close()


@st.composite
def chain_element(draw, key: str) -> str:
    a = ALPH[key]
    v = engine_tests.value(draw, key)
    kind = draw(st.sampled_from(["run", "run", "run", "value", "set", "tol", "bounded", "gap"]))
    if kind == "value":
        return v
    if kind == "set":
        return "[" + ",".join(sorted({engine_tests.value(draw, key) for _ in range(draw(st.integers(1, 3)))})) + "]+"
    if kind == "tol" and a.names is None:
        return f"({draw(st.integers(0, a.size - 1))}~{draw(st.integers(0, 2))})+"
    if kind == "bounded":
        return v + draw(st.sampled_from(["{1,2}", "{2}", "{1,3}"]))
    if kind == "gap":
        return "_"  # a bounded gap: no chain (the general join then)
    return v + "+"


@st.composite
def open_pair(draw) -> str:
    """``K1: _* e e $x e _* AND K2: _* e @$x _*`` and variants: labels on either side, one or
    two references, none at all, one side closed (the general join then)."""
    k1, k2 = draw(st.sampled_from(KEYS)), draw(st.sampled_from(KEYS))
    e1 = [draw(chain_element(k1)) for _ in range(draw(st.integers(1, 4)))]
    e2 = [draw(chain_element(k2)) for _ in range(draw(st.integers(1, 3)))]
    how = draw(st.sampled_from(["ref2", "ref2", "ref2", "ref1", "both", "none", "closed"]))
    def tag(es, i, t):
        es[i] += f" {t}"
    if how in ("ref2", "both"):
        tag(e1, draw(st.integers(0, len(e1) - 1)), "$x")
        tag(e2, draw(st.integers(0, len(e2) - 1)), "@$x")
    if how in ("ref1", "both"):
        tag(e2, draw(st.integers(0, len(e2) - 1)), "$y")
        tag(e1, draw(st.integers(0, len(e1) - 1)), "@$y")
    left = f"{k1}: _* {' '.join(e1)} _*"
    right = f"{k2}: _* {' '.join(e2)}" + ("" if how == "closed" else " _*")
    within = draw(st.sampled_from(["", "", " WITHIN 0.1s", " WITHIN 2s"]))
    return f"{left} AND {right}{within}"


def _answers(searcher, q: str):
    try:
        page = searcher.search(q, limit=MAX_LIMIT)
        mb = searcher.motion_best(q)
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)
    rows = np.arange(len(mb.motion))
    return (page.results, page.total, mb.motion.tolist(), mb.score.tolist(), mb.start.tolist(), mb.end.tolist(),
            mb.covered.tolist(), mb.total, mb.results(rows), mb.fields(rows, lambda p: "1" + p))


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=open_pair(), which=st.integers(0, 2))
def test_the_array_join_is_the_general_join(databases, q, which, monkeypatch):
    index, oracle = databases[which]
    index.clear_caches()
    fast = _answers(index, q)
    with monkeypatch.context() as m:
        m.setattr(evaluate, "OPEN_PAIR_JOIN", False)
        index.clear_caches()
        slow = _answers(index, q)
    assert fast == slow
    with monkeypatch.context() as m:  # in blocks of a few motions' pairs
        m.setattr(evaluate, "_BLOCK_PAIRS", 7)
        index.clear_caches()
        assert _answers(index, q) == fast
    if not isinstance(fast[0], str):  # and the oracle's results (its own general join)
        assert fast[0] == oracle.search(q, limit=MAX_LIMIT).results


def test_perform_s_one_sided_atom_takes_the_array_join(databases, monkeypatch):
    """The shape perform writes goes the array way (no pair tested one by one) and finds
    what the general join finds."""
    index, _ = databases[2]
    q = "support: _* BF+ $one0 _* AND com_disp: _* 3+ @$one0 _*"
    index.clear_caches()
    slow_mode = []
    with monkeypatch.context() as m:
        m.setattr(evaluate.CompiledQuery, "_join", lambda *a, **k: slow_mode.append(1) or [])
        fast = _answers(index, q)
    assert not slow_mode
    with monkeypatch.context() as m:
        m.setattr(evaluate, "OPEN_PAIR_JOIN", False)
        index.clear_caches()
        slow = _answers(index, q)
    assert fast == slow and fast[1] > 0

"""A chain atom's page columns gathered in one compiled pass (``evaluate._page_columns``) are
what the numpy gathers give (the path kept for matches without an element grid), on random
chain atoms over random databases; and the fused page reads each atom's rows from the
ranking (``fuse._rank_best``'s per-atom rows) as it found them by searching."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.engine import _Narrowed, query_candidates
from index.fuse import _rank_best
from index.query.evaluate import _ChainHits, _ChainPage

import test_engine as engine_tests  # noqa: E402
import test_q6_open_pair as pair_tests  # noqa: E402  (its chain elements)


@pytest.fixture(scope="module")
def databases(tmp_path_factory):
    out = engine_tests.seeded_databases(tmp_path_factory, ((31, 30, 0.6), (32, 50, 0.85)), "pg")
    yield out
    for idx, _ in out:
        idx.close()


@st.composite
def chain_atom(draw) -> str:
    key = draw(st.sampled_from(engine_tests.KEYS))
    els = [draw(pair_tests.chain_element(key)) for _ in range(draw(st.integers(1, 4)))]
    if draw(st.booleans()):
        els.insert(draw(st.integers(1, len(els))), "_*")
    pre, post = draw(st.sampled_from(["", "_* "])), draw(st.sampled_from(["", " _*"]))
    return f"{key}: {pre}{' '.join(els)}{post}"


def _chain_hits(index, q):
    compiled = index._compile(q)
    cands = query_candidates(compiled, index.source)
    return compiled._collect(_Narrowed(index.source, cands), None, 10 ** 6)


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=chain_atom(), which=st.integers(0, 1), seed=st.integers(0, 99))
def test_compiled_page_columns_are_the_numpy_gathers(databases, q, which, seed):
    index, _ = databases[which]
    try:
        found = _chain_hits(index, q)
    except Exception:  # noqa: BLE001 - a query the language refuses: nothing to compare
        return
    if not isinstance(found, _ChainHits) or not len(found.cm.motion):
        return
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, len(found.cm.motion), rng.integers(1, 12))
    plain = _ChainHits(found.ca, dataclasses.replace(found.cm, grid=None), found.ra)
    a, b = _ChainPage(found, rows), _ChainPage(plain, rows)
    assert a.mids.tolist() == b.mids.tolist() and a.kf.tolist() == b.kf.tolist()
    assert a.times.tolist() == b.times.tolist() and a.scores.tolist() == b.scores.tolist()
    name = index.source.motion_name
    assert a.fields(name, lambda p: "3" + p) == b.fields(name, lambda p: "3" + p)
    assert a.documents(name) == b.documents(name)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(atoms=st.lists(chain_atom(), min_size=1, max_size=4), which=st.integers(0, 1))
def test_ranked_rows_are_each_atoms_row_of_the_motion(databases, atoms, which):
    index, _ = databases[which]
    bests = []
    for q in atoms:
        try:
            bests.append(index.motion_best(q))
        except Exception:  # noqa: BLE001
            bests.append(None)
    ranked, rows = _rank_best(bests, None, 0.5)
    present = [b for b in bests if b is not None and len(b.motion)]
    assert rows.shape == (len(present), len(ranked["motion"]))
    for b, r in zip(present, rows):
        at = np.searchsorted(b.motion, ranked["motion"])
        at[at >= len(b.motion)] = 0
        want = np.where(b.motion[at] == ranked["motion"], at, -1)
        assert r.tolist() == want.tolist()


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 6), max_size=40))
def test_firsts_are_where_equal_runs_begin(values):
    from index.query.evaluate import _firsts

    m = np.sort(np.array(values, dtype=np.int64))
    assert _firsts(m).tolist() == np.flatnonzero(np.r_[True, m[1:] != m[:-1]]).tolist()
    u = np.array(values, dtype=np.int64)  # unsorted too: each change of value
    assert _firsts(u).tolist() == np.flatnonzero(np.r_[True, u[1:] != u[:-1]]).tolist()

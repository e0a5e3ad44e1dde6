"""``Index.search_json``: the page's JSON document without a Result per row, the same as
``Index.search(...).to_json()`` (keys, their order and values; ``elapsed_ms`` aside), and the
worker's ``query`` replies made from it the same as from the page."""
from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.build import build_index
from index.engine import MAX_LIMIT, open_index
from keys.errors import MotionkeysError
from server import protocol
from server.worker import answer


# the engine tests' random queries of every construct (atoms and composites), their
# golden databases and their chain_mode fixture: one module, imported once
import test_engine as engine_tests  # noqa: E402

golden = engine_tests.golden
ALPH = golden.ALPHABETS

#: every test twice: chain atoms matched as arrays whatever the number of candidates (the
#: path search_json builds straight from arrays), and never (its documents from Results)
chain_mode = engine_tests.chain_mode


@pytest.fixture(scope="module")
def databases(tmp_path_factory):
    """Seeded databases, built once."""
    out = [ix for ix, _ in engine_tests.seeded_databases(tmp_path_factory, ((21, 12, 0.6), (22, 30, 0.3), (23, 20, 0.8)),
                                                          "sj")]
    yield out
    for idx in out:
        idx.close()


def _text(doc: dict) -> str:
    """The document as JSON text without ``elapsed_ms``: equal texts are equal documents with
    their keys in the same order."""
    doc = dict(doc)
    assert isinstance(doc.pop("elapsed_ms"), float)
    return json.dumps(doc)


def _same(index, q, **page):
    """search_json(q, **page) is search(q, **page).to_json(), or raises the same error."""
    try:
        want = index.search(q, **page).to_json()
    except MotionkeysError as exc:
        with pytest.raises(type(exc)) as err:
            index.search_json(q, **page)
        assert str(err.value) == str(exc)
        return None
    got = index.search_json(q, **page)
    assert _text(got) == _text(want)
    return got


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=engine_tests.query(), which=st.integers(0, 2), offset=st.sampled_from([0, 0, 1, 3, 10, 1000]),
       limit=st.sampled_from([0, 1, 2, 5, 20, MAX_LIMIT]))
def test_search_json_is_the_pages_json(databases, q, which, offset, limit):
    _same(databases[which], q, limit=limit, offset=offset)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=engine_tests.atomic(), which=st.integers(0, 2), offset=st.integers(0, 6), limit=st.integers(0, 6))
def test_atoms_pages_at_every_offset(databases, q, which, offset, limit):
    """Atoms (the chain path) with small pages: the ranked cut at the page's last score."""
    _same(databases[which], q, limit=limit, offset=offset)


def test_crafted_queries_with_empty_gaps_and_many_matches(databases, chain_mode):
    queries = ["support: BF+ RF+", "support: _* BF _*", "support: [LF,RF]{2,3} BF", "support: _",
               "support: BF+ _* RF+ _* BF", "disp.right_hand: (3~1)+ 5", "com_disp: [2..5]+",
               "support: BF+ AND com_disp: _* 3 _*", "support: BF+ OR support: RF+", "support: BF+ AND NOT com_disp: 3"]
    seen = 0
    for index in databases:
        for q in queries:
            for offset, limit in ((0, 20), (0, 0), (2, 3), (0, MAX_LIMIT), (7, 1), (10 ** 6, 5)):
                got = _same(index, q, limit=limit, offset=offset)
                seen += bool(got and got["results"])
    assert seen > 50  # the queries match: the documents compared are not all empty


def test_limits_and_the_time_budget_as_in_search(databases):
    from index.query import QueryLimitError, QueryTimeout, UnknownKeyError

    index = databases[0]
    for page in ({"limit": -1}, {"limit": MAX_LIMIT + 1}, {"offset": -1}):
        with pytest.raises(QueryLimitError):
            index.search_json("support: BF+", **page)
    with pytest.raises(QueryLimitError):
        index.search_json("support: " + "BF " * 3000)
    with pytest.raises(UnknownKeyError):
        index.search_json("suport: BF+")
    with pytest.raises(QueryTimeout):
        index.search_json("support: _* [BF,LF] _*", time_budget_s=-1.0)
    assert index.search_json("support: BF+", time_budget_s=60)["elapsed_ms"] >= 0


def _job(q, limit=20, offset=0, budget=2.0, encoding="json"):
    return {"id": "r1", "op": "query", "encoding": encoding,
            "params": {"q": q, "limit": limit, "offset": offset, "time_budget_s": budget}}


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_the_workers_query_replies_are_those_of_the_page(databases, encoding):
    """A worker answers an Index from search_json: the reply is the page's reply (and an
    error the same error reply); a searcher without search_json is answered from its pages."""
    from index.query import QueryTimeout

    index = databases[1]

    class PagesOnly:  # a searcher with pages only (server.fake, a remote client)
        def search(self, *args, **kwargs):
            return index.search(*args, **kwargs)

    for q in ["support: BF+ RF+", "support: _* BF _*", "support: BF+ AND com_disp: _* 3 _*", "suport: BF+"]:
        for limit, offset in ((20, 0), (0, 0), (3, 2)):
            job = _job(q, limit, offset, encoding=encoding)
            new = protocol.loads(answer(index, job), encoding)
            old = protocol.loads(answer(PagesOnly(), job), encoding)
            if old["ok"]:
                new["result"].pop("elapsed_ms"), old["result"].pop("elapsed_ms")
            assert json.dumps(new) == json.dumps(old)
    doc = protocol.loads(answer(index, _job("support: _* [BF,LF] _*", budget=-1.0)), "json")
    assert doc["ok"] is False and doc["error"]["code"] == protocol.error_code_for(QueryTimeout("x"))


# -- Index.search's lazy pages (SearchPage.lazy): the same page as the eager path ------------

def _eager(index, q, limit, offset):
    """The page as ``Index.search`` made it before pages were lazy: ``evaluate_page``'s Results."""
    from index.api import SearchPage
    from index.engine import _Narrowed, query_candidates

    compiled, deadline = index._start(q, limit, offset, None)
    cands = query_candidates(compiled, index.source)
    results, total = compiled.evaluate_page(_Narrowed(index.source, cands), offset=offset, limit=limit,
                                            deadline=deadline)
    return SearchPage(tuple(results), total, offset)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=engine_tests.query(), which=st.integers(0, 2), offset=st.sampled_from([0, 0, 1, 3, 10, 1000]),
       limit=st.sampled_from([0, 1, 2, 5, 20, MAX_LIMIT]))
def test_a_lazy_page_is_the_eager_page(databases, q, which, offset, limit):
    """Every construct, both chain paths: the lazy page's results, fields, equality, repr and
    JSON are the eager page's (its own elapsed time and stats aside)."""
    import dataclasses

    index = databases[which]
    try:
        want = _eager(index, q, limit, offset)
    except MotionkeysError as exc:
        with pytest.raises(type(exc)) as err:
            index.search(q, limit=limit, offset=offset)
        assert str(err.value) == str(exc)
        return
    got = index.search(q, limit=limit, offset=offset)
    assert "results" not in got.__dict__  # not built yet
    assert (got.total, got.offset) == (want.total, want.offset)
    same = dataclasses.replace(want, elapsed_ms=got.elapsed_ms, stats=got.stats)
    assert got == same and repr(got) == repr(same)
    assert isinstance(got.results, tuple) and got.results == want.results
    assert [dataclasses.astuple(r) for r in got.results] == [dataclasses.astuple(r) for r in want.results]
    assert _text(got.to_json()) == _text(same.to_json())
    assert "_build" not in got.__dict__ and set(got.__dict__) == set(same.__dict__)


def test_a_lazy_page_builds_once_on_first_read_and_copies_as_a_page():
    import copy
    import dataclasses
    import pickle
    import threading

    from index.api import ElementMatch, Result, SearchPage

    calls = []
    rows = (Result(3, "walk_01", 2, 9, 0.5, 2.25, 0.75, (ElementMatch("support", "0", 2, 4, 0.5, 1.0),)),
            Result(5, "run_02", 0, 3, 0.0, 0.75, 1.0))

    def build():
        calls.append(1)
        return list(rows)

    def lazy():
        return SearchPage.lazy(build, 12, 4, 1.5, {"candidates": 3})

    eager = SearchPage(rows, 12, 4, 1.5, {"candidates": 3})
    page = lazy()
    assert (page.total, page.offset, page.elapsed_ms, page.stats) == (12, 4, 1.5, {"candidates": 3})
    assert not calls  # reading the other fields builds nothing
    assert page.results == rows and page.results is page.results and len(calls) == 1
    assert page == eager and repr(page) == repr(eager) and page.to_json() == eager.to_json()
    with pytest.raises(AttributeError, match="no attribute 'resluts'"):
        page.resluts  # noqa: B018
    with pytest.raises(dataclasses.FrozenInstanceError):
        page.results = ()
    # copies and pickles of an unread page are whole pages (the builder is not copied)
    for make in (lambda p: pickle.loads(pickle.dumps(p)), copy.copy, copy.deepcopy,
                 lambda p: dataclasses.replace(p, total=12)):
        p = lazy()
        c = make(p)
        assert c == eager and "_build" not in c.__dict__ and "results" in c.__dict__
    assert dataclasses.asdict(lazy()) == dataclasses.asdict(eager)
    assert SearchPage.lazy(lambda: [], 0).results == () and SearchPage.lazy(lambda: [], 0).stats == {}
    # threads reading an unread page all get its results
    page, got = lazy(), []
    ts = [threading.Thread(target=lambda: got.append(page.results)) for _ in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert got == [rows] * 8


def test_a_lazy_page_read_after_its_index_is_closed(tmp_path):
    """A page's builder keeps what it reads (gathered columns, hits, the names): reading an
    unread page after ``Index.close`` dropped the memory maps gives the page."""
    import gc

    db = golden.synthetic_database(21, motions=12, max_keyframes=30, run_p=0.6)
    path = build_index(db, ALPH, tmp_path / "idx")
    queries = ("support: BF+", "support: _* BF+ RF+", "support: BF+ AND support: RF+")
    with open_index(path) as ix:
        eager = [ix.search(q, limit=5).results for q in queries]
        pages = [ix.search(q, limit=5) for q in queries]
        assert all("results" not in p.__dict__ for p in pages)
    gc.collect()
    assert [p.results for p in pages] == eager and all(eager)

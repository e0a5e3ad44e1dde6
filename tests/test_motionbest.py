"""Per-motion best matches as arrays (index.query.evaluate.MotionBest, index.fuse.motion_best_fn) and
the fused search over them (index.fuse.fuse_best): the same as the fusion of whole pages."""
from __future__ import annotations


import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.engine import MAX_LIMIT
from index.fuse import fuse_search, motion_best_fn, motion_keyframes
from keys.errors import MotionkeysError


# the engine tests' random queries of every construct (atoms and composites), their
# golden databases and their chain_mode fixture: one module, imported once
import test_engine as engine_tests  # noqa: E402

golden = engine_tests.golden
ALPH = golden.ALPHABETS


#: every test twice: chain atoms matched as arrays whatever the number of candidates (the chain
#: matcher's arrays), and never (the plain matcher's hits); the engine tests' own fixture
chain_mode = engine_tests.chain_mode


@pytest.fixture(scope="module")
def databases(tmp_path_factory):
    """Seeded databases, built once: (index, oracle)."""
    out = engine_tests.seeded_databases(tmp_path_factory, ((11, 12, 0.6), (12, 30, 0.3), (13, 20, 0.8)), "mb")
    yield out
    for idx, _ in out:
        idx.close()


def _first_per_motion(results):
    """Per motion, its first result in the ranked list, and the keyframes all its results span."""
    first, covered = {}, {}
    for r in results:
        first.setdefault(r.motion_id, r)
        covered[r.motion_id] = covered.get(r.motion_id, 0) + r.end_keyframe - r.start_keyframe + 1
    return first, covered


def _check_best(searcher, best_fn, q):
    try:
        page = searcher.search(q, limit=MAX_LIMIT)
    except MotionkeysError as exc:
        with pytest.raises(type(exc)):
            best_fn(q, None)
        return
    mb = best_fn(q, None)
    first, covered = _first_per_motion(page.results)
    ms = sorted(first)
    assert mb.motion.tolist() == ms and mb.total == page.total
    assert mb.score.tolist() == [first[m].score for m in ms]
    assert mb.start.tolist() == [first[m].start_keyframe for m in ms]
    assert mb.end.tolist() == [first[m].end_keyframe for m in ms]
    assert mb.covered.tolist() == [covered[m] for m in ms]
    rows = np.arange(len(ms))[::-1]  # any order of rows
    assert mb.results(rows) == [first[ms[i]] for i in rows]


@settings(max_examples=120, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=engine_tests.query(), which=st.integers(0, 2))
def test_motion_best_is_each_motions_first_result(databases, q, which):
    index, oracle = databases[which]
    _check_best(index, motion_best_fn(index), q)
    _check_best(oracle, motion_best_fn(oracle), q)


@settings(max_examples=80, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(atoms=st.lists(engine_tests.atomic(), min_size=1, max_size=4), which=st.integers(0, 2),
       limit=st.integers(0, 12), discount=st.booleans())
def test_fused_search_over_motion_bests_equals_fusing_whole_pages(databases, atoms, which, limit, discount):
    index, oracle = databases[which]
    kf = motion_keyframes(index) if discount else None
    for s in (index, oracle):
        try:
            old = fuse_search(s, atoms, limit=limit, atom_limit=MAX_LIMIT, keyframes=kf, per_motion=False)
        except MotionkeysError as exc:
            with pytest.raises(type(exc)):
                fuse_search(s, atoms, limit=limit, keyframes=kf)
            continue
        new = fuse_search(s, atoms, limit=limit, keyframes=kf)  # atom_limit unused: every motion
        assert new.stats["per_motion"] and "per_motion" not in old.stats
        assert new.results == old.results and new.total == old.total
        for k in ("atoms", "atom_totals", "rank_keys"):
            assert new.stats[k] == old.stats[k], k
    try:  # and the index answers what the oracle answers
        a = fuse_search(index, atoms, limit=limit, keyframes=kf).results
    except MotionkeysError:
        return
    assert a == fuse_search(oracle, atoms, limit=limit, keyframes=kf).results


def test_where_the_atom_limit_truncated_every_motion_is_seen(databases):
    index, _ = databases[1]
    atoms = ["support: _* [LF,RF,BF] _*", "com_disp: (3~2)+"]
    whole = fuse_search(index, atoms, limit=30, atom_limit=MAX_LIMIT, per_motion=False)
    cut = fuse_search(index, atoms, limit=30, atom_limit=3, per_motion=False)
    new = fuse_search(index, atoms, limit=30, atom_limit=3)
    assert cut.total < whole.total  # the old path lost motions beyond each atom's page
    assert new.results == whole.results and new.total == whole.total


def test_a_searcher_without_motion_best_is_searched_page_by_page(databases):
    index, oracle = databases[0]
    asked = []

    class Remote:  # a client: pages only
        def info(self):
            return {}

        def search(self, q, *, limit=100, offset=0, time_budget_s=None):
            asked.append(limit)
            return index.search(q, limit=limit, offset=offset, time_budget_s=time_budget_s)

    assert motion_best_fn(Remote()) is None and motion_best_fn(oracle) is not None
    atoms = ["support: BF+ RF+", "com_disp: (2~1)+"]
    got = fuse_search(Remote(), atoms, atom_limit=500)
    assert asked == [500, 500] and "per_motion" not in got.stats
    assert got.results == fuse_search(index, atoms).results


def test_errors_and_the_time_budget_as_in_search(databases):
    from index.fuse import AtomError
    from index.query import QueryTimeout, UnknownKeyError

    index, _ = databases[0]
    with pytest.raises(UnknownKeyError):
        index.motion_best("suport: BF+")
    with pytest.raises(AtomError) as err:
        fuse_search(index, ["support: BF+", "suport: BF+"])
    assert err.value.atom == 1 and isinstance(err.value.cause, UnknownKeyError)
    with pytest.raises(QueryTimeout):
        index.motion_best("support: _* BF _* RF _*", time_budget_s=-1.0)


@settings(deadline=None, max_examples=150)
@given(st.lists(st.tuples(st.integers(0, 4), st.integers(0, 20), st.integers(0, 6), st.sampled_from([0.0, -0.5, -1.0])),
                min_size=1, max_size=40))
def test_best_per_motion_is_the_lexsort_first(rows):
    """``walk.best_per_motion`` over rows sorted by motion and start: per motion the row a
    stable ``np.lexsort((start, start - end, neg, motion))`` puts first, and the keyframes
    spanned summed (what ``motion_best`` took from a sort of every row)."""
    from index.query.walk import best_per_motion

    rows = sorted(rows, key=lambda r: (r[0], r[1]))
    motion = np.array([r[0] for r in rows], dtype=np.int64)
    start = np.array([r[1] for r in rows], dtype=np.int64)
    end = start + np.array([r[2] for r in rows], dtype=np.int64)
    neg = np.array([r[3] for r in rows], dtype=np.float64)
    best, covered = best_per_motion(motion, start, end, neg)
    order = np.lexsort((start, start - end, neg, motion))
    first = order[np.r_[True, motion[order][1:] != motion[order][:-1]]]
    assert best.tolist() == first.tolist()
    want = [int((end - start + 1)[motion == m].sum()) for m in np.unique(motion)]
    assert covered.tolist() == want


# --- the fused page made from MotionBest.fields (element paths moved by the engine) ---------

def _moved_the_old_way(atom, r):
    """Result ``r`` with its element matches moved under atom ``atom`` as the fusion moved
    them before ``MotionBest.fields``: ``index.fuse._atom_matches`` on the engine's Result."""
    from dataclasses import replace

    from index.fuse import _atom_matches

    return replace(r, matches=tuple(_atom_matches(atom, r)))


def _fused_the_old_way(bests, limit, keyframes):
    """The fused page as ``index.fuse._best_results`` made it before ``MotionBest.fields``:
    each atom's ``Result``s (``MotionBest.results``), their element matches copied under the
    atom (``_atom_matches``), one more ``Result`` per motion with the fused score."""
    from index.api import make_result
    from index.fuse import _atom_matches, rank_best

    ranked = rank_best(bests, keyframes=keyframes)
    present = [(i, b) for i, b in enumerate(bests) if b is not None and len(b.motion)]
    out = []
    for m, score, best_atom in zip(ranked["motion"][:limit].tolist(), ranked["score"][:limit].tolist(),
                                   ranked["best_atom"][:limit].tolist()):
        matches, best = [], None
        for k, (atom, b) in enumerate(present):
            row = np.flatnonzero(b.motion == m)
            if len(row):
                r = b.results(row)[0]
                matches += _atom_matches(atom, r)
                if k == best_atom:
                    best = r
        out.append(make_result(best.motion_id, best.motion_name, best.start_keyframe, best.end_keyframe,
                               best.start_time, best.end_time, score, tuple(matches)))
    return out


@settings(max_examples=100, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=engine_tests.query(), which=st.integers(0, 2), atom=st.integers(0, 3), seed=st.integers(0, 2 ** 16))
def test_fields_are_the_results_with_their_paths_moved(databases, q, which, atom, seed):
    """``MotionBest.fields(rows, path)``: each row's Result fields, its element paths already
    moved, identical (values and types: the reprs agree) to the Results moved afterwards;
    without ``path``, exactly the Results. Composite queries too (paths "1", "1.2": moved to
    "<atom>.1", "<atom>.1.2")."""
    from functools import partial

    from index.api import make_result
    from index.fuse import _atom_path

    for s in databases[which]:
        try:
            mb = s.motion_best(q)
        except MotionkeysError:
            continue
        rng = np.random.default_rng(seed)
        rows = rng.permutation(len(mb.motion))[: rng.integers(0, 12)]  # any rows, any order
        results = mb.results(rows)
        plain = [make_result(*f) for f in mb.fields(rows)]
        assert plain == results and repr(plain) == repr(results)
        moved = [make_result(*f) for f in mb.fields(rows, partial(_atom_path, atom))]
        want = [_moved_the_old_way(atom, r) for r in results]
        assert moved == want and repr(moved) == repr(want)


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(atoms=st.lists(engine_tests.query(), min_size=1, max_size=4), which=st.integers(0, 2),
       limit=st.integers(0, 12), discount=st.booleans())
def test_the_fused_page_is_the_old_construction(databases, atoms, which, limit, discount):
    """fuse_search's page (made from ``MotionBest.fields``) is identical, values and types,
    to the page made the old way from the atoms' Results, and to the fusion of whole pages;
    any queries as atoms, composites included."""
    index, oracle = databases[which]
    kf = motion_keyframes(index) if discount else None
    for s in (index, oracle):
        try:
            bests = [s.motion_best(a) for a in atoms]
        except MotionkeysError:
            continue
        got = list(fuse_search(s, atoms, limit=limit, keyframes=kf).results)
        want = _fused_the_old_way(bests, limit, kf)
        assert got == want and repr(got) == repr(want)
        pages = list(fuse_search(s, atoms, limit=limit, atom_limit=MAX_LIMIT, keyframes=kf, per_motion=False).results)
        assert got == pages and repr(got) == repr(pages)


@pytest.mark.parametrize("q", ["support: BF _* RF", "(support: LF _* BF _* RF) OR (com_disp: 3 _* 2)"])
def test_fields_leave_out_an_empty_gap_as_the_results_do(databases, q):
    """A chain's inner ``_*`` that matched nothing is no element of its row (the chain
    page's absent elements): the moved fields leave it out where the Results do."""
    from functools import partial

    from index.api import make_result
    from index.fuse import _atom_path

    index, oracle = databases[1]
    for s in (index, oracle):
        mb = s.motion_best(q)
        rows = np.arange(len(mb.motion))
        results = mb.results(rows)
        assert len({len(r.matches) for r in results}) > 1  # some rows without their gap element
        moved = [make_result(*f) for f in mb.fields(rows, partial(_atom_path, 2))]
        want = [_moved_the_old_way(2, r) for r in results]
        assert moved == want and repr(moved) == repr(want)

"""index.fuse: the fused search of several atoms, on any Searcher (index, oracle, callable)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from index.api import ElementMatch, Result, SearchPage
from index.fuse import (
    AtomError, LENGTH_ALPHA, fuse_best, fuse_pages, fuse_results, fuse_search, motion_keyframes, search_atoms,
)
from index.query.evaluate import MotionBest
from keys.errors import MotionkeysError


def _result(mid: int, score: float, start: int = 0, key: str = "support") -> Result:
    matches = (ElementMatch(key, "0", start, start + 3, start / 10, (start + 3) / 10),
               ElementMatch(key, "0.1", start + 1, start + 2, (start + 1) / 10, (start + 2) / 10))
    return Result(mid, f"m{mid}", start, start + 3, start / 10, (start + 3) / 10, score, matches)


def test_fused_scores_ties_and_per_atom_spans():
    a = [_result(1, 1.0), _result(2, 0.9), _result(2, 0.95, 5)]
    b = [_result(2, 0.8, 9, "com_disp"), _result(3, 1.0, 2, "com_disp")]
    fused = fuse_results([a, b])
    # motion 2: (0.95 + 0.8) / 2; motions 1 and 3 tie at 0.5: motion id decides
    assert [(r.motion_id, r.score) for r in fused] == [(2, 0.875), (1, 0.5), (3, 0.5)]
    top = fused[0]
    assert (top.start_keyframe, top.end_keyframe) == (5, 8)  # the span of its best single match
    # one entry per atom's best match in the motion, paths moved under the atom's index
    assert [(m.key, m.path, m.start_keyframe) for m in top.matches] == [
        ("support", "0", 5), ("support", "0.1", 6), ("com_disp", "1", 9), ("com_disp", "1.1", 10)]
    assert [m.path for m in fused[2].matches] == ["1", "1.1"]
    assert fuse_results([a, b], limit=1) == fused[:1] and fuse_results([]) == []


def test_more_atoms_matched_breaks_equal_scores():
    a = [_result(4, 0.5), _result(5, 1.0)]
    b = [_result(4, 0.5)]
    assert [r.motion_id for r in fuse_results([a, b])] == [4, 5]  # both 0.5; motion 4 matched twice


def test_long_motions_are_discounted():
    a = [_result(0, 1.0), _result(1, 1.0)]
    lengths = np.array([400, 40, 40, 40])  # motion 0 is ten times the median
    assert [r.motion_id for r in fuse_results([a])] == [0, 1]
    fused = fuse_results([a], keyframes=lengths)
    assert [r.motion_id for r in fused] == [1, 0] and fused[1].score == pytest.approx(10 ** -LENGTH_ALPHA)
    # no discount: both score 1, and the tie goes to the shorter motion
    assert [(r.motion_id, r.score) for r in fuse_results([a], keyframes=lengths, alpha=0.0)] == [(1, 1.0), (0, 1.0)]


def test_ties_go_to_the_shorter_motion_then_to_more_matched_keyframes():
    lengths = np.array([50, 30, 30, 40, 20, 30])  # median 30
    a = [_result(0, 1.0), _result(3, 1.0), _result(5, 1.0), _result(1, 1.0), _result(2, 1.0), _result(2, 1.0, 10),
         _result(4, 1.0)]
    b = [_result(m, 1.0, 0, "travel") for m in (4, 1, 2, 3, 5, 0)]
    keys = []
    fused = fuse_results([a, b], keyframes=lengths, rank_keys=keys)
    # motions 1, 2, 4, 5 (at most the median) score 1; 3 (40) and 0 (50) are discounted. Among
    # the four: the shortest (4), then the one whose matches span more keyframes (2: three
    # matches of 4 keyframes), then motion id (1 and 5: two matches each)
    assert [r.motion_id for r in fused] == [4, 2, 1, 5, 3, 0] and {r.score for r in fused[:4]} == {1.0}
    assert keys[:4] == [(1.0, 2, 20, 8), (1.0, 2, 30, 12), (1.0, 2, 30, 8), (1.0, 2, 30, 8)]
    assert keys[4][2:] == (40, 8) and keys[4][0] == pytest.approx((40 / 30) ** -LENGTH_ALPHA, abs=1e-6)
    # without lengths only the score and the atoms matched rank (matched keyframes alone would
    # favour long motions), then motion id
    assert [r.motion_id for r in fuse_results([a, b])] == [0, 1, 2, 3, 4, 5]
    keys.clear()
    fuse_results([a, b], limit=2, rank_keys=keys)
    assert keys == [(1.0, 2, None, 8), (1.0, 2, None, 8)]


def test_pages_none_pages_and_stats():
    pages = [SearchPage((_result(7, 0.8),), 12, 0, 2.5), None, SearchPage((_result(8, 0.6),), 3, 0, 1.0)]
    page = fuse_pages(pages, limit=5)
    assert [(r.motion_id, r.score) for r in page.results] == [(7, round(0.8 / 3, 6)), (8, 0.2)]
    assert page.total == 2 and page.elapsed_ms == 3.5
    assert page.stats == {"atoms": 3, "atom_totals": [12, 0, 3], "atom_ms": [2.5, 0.0, 1.0],
                          "rank_keys": [(round(0.8 / 3, 6), 1, None, 4), (0.2, 1, None, 4)]}
    asked = []
    got = search_atoms(lambda q, n: asked.append((q, n)) or pages[len(asked) - 1], ["a", "b", "c"], limit=5,
                       atom_limit=77)
    assert asked == [("a", 77), ("b", 77), ("c", 77)] and got == page


@st.composite
def result_lists(draw):
    n_atoms = draw(st.integers(1, 4))
    return [[_result(draw(st.integers(0, 9)), draw(st.integers(0, 20)) / 20, draw(st.integers(0, 5)))
             for _ in range(draw(st.integers(0, 12)))] for _ in range(n_atoms)]


@settings(max_examples=150, deadline=None)
@given(result_lists(), st.integers(0, 12), st.booleans())
def test_fusion_is_the_mean_of_best_scores(lists, limit, discount):
    """Against the definition, motion by motion: mean over atoms of the best score (0 where
    an atom missed), discounted by length, rounded, ranked by (score, atoms matched, id) or,
    with lengths, by (score, atoms matched, length, matched keyframes, id)."""
    keyframes = np.array([10, 20, 30, 40, 50, 60, 200, 80, 90, 10]) if discount else None
    median = float(np.median(keyframes)) if discount else 1.0
    want = {}
    for m in {r.motion_id for rs in lists for r in rs}:
        best = [max((r.score for r in rs if r.motion_id == m), default=None) for rs in lists]
        hits = sum(b is not None for b in best)
        s = sum(b for b in best if b is not None)
        if discount:
            s /= max(1.0, keyframes[m] / median) ** LENGTH_ALPHA
        covered = sum(r.end_keyframe - r.start_keyframe + 1 for rs in lists for r in rs if r.motion_id == m)
        tie = (int(keyframes[m]), -covered) if discount else ()
        want[m] = (round(s / len(lists), 6), hits, tie)
    order = sorted(want, key=lambda m: (-want[m][0], -want[m][1]) + want[m][2] + (m,))[:limit]
    keys = []
    fused = fuse_results(lists, limit, keyframes, rank_keys=keys)
    assert [r.motion_id for r in fused] == order and len(keys) == len(fused)
    for r in fused:
        assert r.score == want[r.motion_id][0]
        atoms = {int(m.path.split(".")[0]) for m in r.matches}
        assert atoms == {i for i, rs in enumerate(lists) if any(x.motion_id == r.motion_id for x in rs)}


def _motion_best(results) -> MotionBest | None:
    """An atom's per-motion best matches as an engine reports them, from its result list:
    per motion the first result with the best score, and the keyframes all its results span."""
    best, covered = {}, {}
    for r in results:
        if r.motion_id not in best or r.score > best[r.motion_id].score:
            best[r.motion_id] = r
        covered[r.motion_id] = covered.get(r.motion_id, 0) + r.end_keyframe - r.start_keyframe + 1
    if not results:
        return None  # fuse_best takes None for an atom without results
    ms = sorted(best)
    col = lambda f: np.array([f(best[m]) for m in ms], dtype=np.int64)  # noqa: E731
    return MotionBest(np.array(ms, dtype=np.int64), np.array([best[m].score for m in ms], dtype=np.float64),
                      col(lambda r: r.start_keyframe), col(lambda r: r.end_keyframe),
                      np.array([covered[m] for m in ms], dtype=np.int64), len(results),
                      lambda rows: [best[ms[i]] for i in rows.tolist()])


@settings(max_examples=150, deadline=None)
@given(result_lists(), st.integers(0, 12), st.booleans())
def test_fusing_per_motion_bests_is_fusing_the_lists(lists, limit, discount):
    """fuse_best over each atom's per-motion best matches gives what fuse_results gives over
    the atoms' whole lists: results, scores, element matches and rank keys."""
    keyframes = np.array([10, 20, 30, 40, 50, 60, 200, 80, 90, 10]) if discount else None
    want_keys, got_keys = [], []
    want = fuse_results(lists, limit, keyframes, rank_keys=want_keys)
    got = fuse_best([_motion_best(rs) for rs in lists], limit=limit, keyframes=keyframes, rank_keys=got_keys)
    assert got == want and got_keys == want_keys


# --- on real searchers ----------------------------------------------------------------------

def _golden():
    """tests/golden/make_golden.py (synthetic key databases made in code)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent / "golden" / "make_golden.py"
    spec = importlib.util.spec_from_file_location("make_golden", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


ATOMS = ["support: BF+ RF+", "com_disp: (2~1)+ (3~1)+", "support: LF+", "disp.right_hand: _* (7~1) _*"]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A small real index and the oracle over the same synthetic database."""
    from index.build import build_index
    from index.engine import open_index
    from index.oracle import Oracle

    golden = _golden()
    db = golden.synthetic_database(3, motions=40)
    idx = open_index(build_index(db, golden.ALPHABETS, tmp_path_factory.mktemp("fuse") / "small.idx"))
    yield idx, Oracle(db, golden.ALPHABETS)
    idx.close()


def test_fuse_search_is_search_atoms_on_index_and_oracle(small):
    idx, oracle = small
    kf = motion_keyframes(idx)
    assert kf is not None and len(kf) == 40 and motion_keyframes(oracle) is None
    for discount in (None, kf):
        local = search_atoms(lambda q, n: idx.search(q, limit=n), ATOMS, limit=15, atom_limit=1000,
                             keyframes=discount)
        fused = fuse_search(idx, ATOMS, limit=15, atom_limit=1000, keyframes=discount)
        assert fused.results == local.results and fused.results, discount is None
        assert fused.total == local.total and fused.stats["atom_totals"] == local.stats["atom_totals"]
        assert fuse_search(oracle, ATOMS, limit=15, atom_limit=1000, keyframes=discount).results == fused.results


def test_an_atom_error_names_the_atom_and_keeps_its_cause(small):
    from index.query import QuerySyntaxError, UnknownKeyError

    idx, _ = small
    with pytest.raises(AtomError) as err:
        fuse_search(idx, ["support: BF+", "suport: BF+"])
    assert err.value.atom == 1 and isinstance(err.value.cause, UnknownKeyError)
    assert "atom 2 of 2 ('suport: BF+')" in str(err.value) and isinstance(err.value, MotionkeysError)
    with pytest.raises(AtomError) as err:
        fuse_search(idx, ["support: BF+ ("])
    assert isinstance(err.value.cause, QuerySyntaxError)


def test_the_time_budget_is_shared_by_the_atoms():
    budgets = []

    class Slow:
        def info(self):
            return {}

        def search(self, q, *, limit=100, offset=0, time_budget_s=None):
            budgets.append(time_budget_s)
            import time
            time.sleep(0.05)
            return SearchPage((), 0)

    fuse_search(Slow(), ["a", "b", "c"], time_budget_s=1.0)
    assert budgets[0] == pytest.approx(1.0, abs=0.01)
    assert budgets[0] > budgets[1] + 0.04 and budgets[1] > budgets[2] + 0.04
    budgets.clear()
    fuse_search(Slow(), ["a", "b"])
    assert budgets == [None, None]


# --- the compiled ranking --------------------------------------------------------------------

@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.floats(-1.0, 2.0), st.integers(0, 10 ** 6).map(lambda k: (k + 0.5) / 1e6),
                          st.sampled_from([1.25e-5, 0.1234565, 0.0000005, 2.5e9, 0.0, 1.0])),
                min_size=1, max_size=20, unique=True))
def test_ranked_scores_are_rounded_as_python_rounds(scores):
    """A midpoint of the 6th decimal (and anything near one) goes to Python's own round."""
    from index.fuse import rank_best

    ms = np.arange(len(scores), dtype=np.int64)
    b = MotionBest(ms, np.array(scores), ms, ms, np.ones(len(ms), dtype=np.int64), len(ms))
    got = rank_best([b])
    assert dict(zip(got["motion"].tolist(), got["score"].tolist())) == {i: round(s, 6) for i, s in enumerate(scores)}


def test_scores_next_to_a_rounding_midpoint_are_rounded_as_python_rounds():
    """The compiled rounding decides by the exact binary value (Python's round) where a score
    lies within a hair of a 6th-decimal midpoint: the means of two or three rounded scores
    (half a unit or a third apart), odd multiples of 1/128 (exact midpoints: half to even),
    exact decimals and their neighbouring doubles."""
    from index.fuse import rank_best

    rng = np.random.default_rng(5)
    n = 20_000
    r = [np.round(rng.random(n), 6) for _ in range(3)]
    k = rng.integers(0, 2_000_000, n)
    values = np.concatenate([(r[0] + r[1]) / 2, (r[0] + r[1] + r[2]) / 3, (k + 0.5) / 1e6, k / 1e6,
                             np.arange(1, 2 * n, 2) / 128, rng.random(n) * 1e3, [0.0, 5e-7, 0.9999995, 1e-300]])
    values = np.concatenate([values, np.nextafter(values, 0.0), np.nextafter(values, 2e3)])
    ms = np.arange(len(values), dtype=np.int64)
    got = rank_best([MotionBest(ms, values, ms, ms, np.ones(len(ms), dtype=np.int64), len(ms))])
    rounded = np.empty(len(values))
    rounded[got["motion"]] = got["score"]
    assert rounded.tolist() == [round(v, 6) for v in values.tolist()]


@st.composite
def many_bests(draw):
    """Up to 6 atoms' per-motion best matches (some None) over up to 400 motions, scores on a
    coarse grid (many ties) or rounded to 6 places, and keyframes per motion for all of them,
    some or none."""
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    motions, grid = draw(st.integers(1, 400)), draw(st.booleans())
    bests = []
    for _ in range(draw(st.integers(1, 6))):
        if rng.random() < 0.15:
            bests.append(None)
            continue
        ms = np.flatnonzero(rng.random(motions) < rng.random()).astype(np.int64)
        score = rng.integers(0, 5, len(ms)) / 4 if grid else np.round(rng.random(len(ms)), 6)
        covered = rng.integers(1, 4, len(ms)).astype(np.int64)
        bests.append(MotionBest(ms, score, ms, ms, covered, len(ms)))
    known = draw(st.sampled_from([0, motions // 2, motions]))
    keyframes = rng.integers(1, 6, known).astype(np.int64) * 10 if known else None
    return bests, keyframes


@settings(max_examples=120, deadline=None)
@given(many_bests())
def test_the_compiled_ranking_of_many_motions_is_the_dictionary_ranking(case):
    """rank_best (one compiled merge, sum, rounding and sort) ranks as the per-motion
    dictionaries of fuse_results do (index.fuse._rank), hundreds of motions with many ties."""
    from index.fuse import _rank, rank_best

    bests, keyframes = case
    per_atom = [{} if b is None else dict(zip(b.motion.tolist(), b.score.tolist())) for b in bests]
    covered: dict = {}
    for b in bests:
        for m, c in zip([] if b is None else b.motion.tolist(), [] if b is None else b.covered.tolist()):
            covered[m] = covered.get(m, 0) + c
    keys: list = []
    order, score, best = _rank(per_atom, covered, 10 ** 6, keyframes, LENGTH_ALPHA, keys)
    got = rank_best(bests, keyframes=keyframes)
    assert got["motion"].tolist() == order
    assert got["score"].tolist() == [score[m] for m in order]
    lengths = [None if k < 0 else k for k in got["length"].tolist()]
    assert list(zip(got["score"].tolist(), got["hits"].tolist(), lengths, got["covered"].tolist())) == keys
    present = [i for i, b in enumerate(bests) if b is not None and len(b.motion)]
    assert [present[a] for a in got["best_atom"].tolist()] == [best[m] for m in order]


def test_the_fused_page_is_built_when_first_read(small):
    """fuse_search ranks now and makes the page's Results on their first read (a caller that
    reads only the ranking never pays for them): the same Results, pickled and compared alike."""
    import pickle

    idx, _ = small
    kf = motion_keyframes(idx)
    page = fuse_search(idx, ATOMS, limit=7, keyframes=kf)
    assert "results" not in page.__dict__
    copy = pickle.loads(pickle.dumps(page))  # builds them first
    eager = fuse_best([idx.motion_best(a) for a in ATOMS], limit=7, keyframes=kf)
    assert page.results == tuple(eager) and len(eager) == 7 and copy == page
    empty = fuse_search(idx, ATOMS[:1], limit=0, keyframes=kf)
    assert empty.results == () and empty.total > 0


@settings(max_examples=150, deadline=None)
@given(result_lists(), st.integers(0, 12), st.booleans())
def test_the_whole_ranking_begins_with_the_page(lists, limit, discount):
    keyframes = np.array([10, 20, 30, 40, 50, 60, 200, 80, 90, 10]) if discount else None
    bests = [_motion_best(rs) for rs in lists]
    ranking, keys, all_keys = {}, [], []
    page = fuse_best(bests, limit=limit, keyframes=keyframes, rank_keys=keys, ranking=ranking)
    every = fuse_results(lists, 100, keyframes, rank_keys=all_keys)
    assert ranking["motion"].tolist() == [r.motion_id for r in every]
    assert ranking["motion"][:limit].tolist() == [r.motion_id for r in page]
    lengths = [None if k < 0 else k for k in ranking["length"].tolist()]
    assert list(zip(ranking["score"].tolist(), ranking["hits"].tolist(), lengths,
                    ranking["covered"].tolist())) == all_keys


def test_fuse_search_reports_the_whole_ranking_when_asked(small):
    idx, _ = small
    kf = motion_keyframes(idx)
    page = fuse_search(idx, ATOMS[:2], limit=3, keyframes=kf, ranking=True)
    ranking = page.stats["ranking"]
    assert len(ranking["motion"]) == page.total > 3
    assert ranking["motion"][:3].tolist() == [r.motion_id for r in page.results]
    whole = fuse_search(idx, ATOMS[:2], limit=1000, keyframes=kf)
    assert ranking["motion"].tolist() == [r.motion_id for r in whole.results]
    assert "ranking" not in whole.stats


def test_warm_compiles_the_ranking_every_real_fusion_uses():
    """index.fuse.warm (a server worker calls it before it reports ready) gives the compiled
    ranking the argument types of real rankings: one and two atoms, with and without
    lengths, add no signature after it (in a fresh process: this one has ranked already)."""
    import subprocess
    import sys

    code = """
import numpy as np
from index import fuse
from index.query.evaluate import MotionBest
assert not fuse._rank_rows.signatures
fuse.warm()
signatures = list(fuse._rank_rows.signatures)
assert len(signatures) == 1, signatures
ms = np.array([1, 4, 7], dtype=np.int64)
b = MotionBest(ms, np.array([0.5, 1.0, 0.25]), ms, ms + 2, np.full(3, 3, dtype=np.int64), 3)
one = fuse.rank_best([b])
fuse.rank_best([b, None, MotionBest(ms[1:], np.array([0.9, 0.1]), ms[1:], ms[1:], np.ones(2, np.int64), 2)],
               keyframes=np.arange(10, dtype=np.int32))
assert list(fuse._rank_rows.signatures) == signatures, (signatures, fuse._rank_rows.signatures)
assert one["motion"].tolist() == [4, 1, 7], one
print("ok")
"""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_motion_best_fields_without_a_fields_builder_move_the_results_paths():
    """``MotionBest.fields`` of a MotionBest made with ``build`` alone (a fake, the tests'
    ``_motion_best``): its Results' fields, element paths moved by ``path``; where no path
    moves, the Result's own matches (shared, not copied)."""
    from functools import partial

    from index.fuse import _atom_path

    plain = _result(4, 0.5)  # paths "0", "0.1"
    composite = Result(7, "m7", 1, 6, 0.1, 0.6, 0.25, (ElementMatch("support", "1", 1, 6, 0.1, 0.6),
                                                         ElementMatch("support", "1.2", 2, 3, 0.2, 0.3)))
    b = _motion_best([plain, composite])
    fields = lambda f: (f.motion_id, f.motion_name, f.start_keyframe, f.end_keyframe,  # noqa: E731
                        f.start_time, f.end_time, f.score)
    got = b.fields([1, 0], partial(_atom_path, 2))
    assert [f[:7] for f in got] == [fields(composite), fields(plain)]
    assert [[m.path for m in f[7]] for f in got] == [["2.1", "2.1.2"], ["2", "2.1"]]
    assert [(m.key, m.start_keyframe, m.end_keyframe, m.start_time, m.end_time) for m in got[0][7]] == [
        ("support", 1, 6, 0.1, 0.6), ("support", 2, 3, 0.2, 0.3)]
    same = b.fields([0], partial(_atom_path, 0))  # atom 0 of a one-atom query: nothing moves
    assert same[0][7] is plain.matches and Result(*same[0]) == plain
    assert b.fields([0])[0][7] is plain.matches and b.fields([]) == []
    assert [m.path for m in b.fields([1], partial(_atom_path, 0))[0][7]] == ["0.1", "0.1.2"]

"""Gap atoms of whole runs and their lookups (session 7): ``walk.runs_chain`` (a chain whose
every element is ``v+`` matched from its pieces' occurrences alone), ``suffix.joined_rows``
(the pieces' occurrences in the motions holding all of them) and ``KeySuffixIndex.grams`` /
``_exact_range`` (a factor of single values looked up from tables of its first runs). Each is
held to the path it replaces (``plain_chain``, two ``occurrence_rows`` passes, the trie walk)
and the engine's answers to the brute-force oracle, on databases made here."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import index.suffix as suffix
from index.build import build_index
from index.engine import MAX_LIMIT, open_index
from index.oracle import Oracle
from index.query import chain as chain_module
from index.query import compile_query
from keys.alphabet import Alphabet
from keys.errors import MotionkeysError

import test_review5 as review5  # noqa: E402  (its motion maker)
from test_review5 import index_sized_keys  # noqa: F401,E402  (autouse: no whole-key scans)

#: k: 5 symbols (uint8 run text, both gram tables); w: 256 (uint16, no tables: binary search)
ALPH = {"k": Alphabet(0.0, 4.0, 1.0), "w": Alphabet(0.0, 255.0, 1.0)}
MAPS = {"k": (0, 1, 2, 3, 4), "w": (254, 255, 253, 0, 7)}

_SETTINGS = dict(deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _db(seed: int, motions: int = 30, lengths=(1, 1, 2, 3, 255, 256)) -> list:
    """Motions of 0..40 runs of 5 values (value 4 rare), run lengths around the 255 cap."""
    rng = np.random.default_rng(seed)
    out = []
    for m in range(motions):
        ks, last = [], -1
        for _ in range(int(rng.integers(0, 41))):
            v = int(rng.choice(5, p=[0.28, 0.28, 0.22, 0.17, 0.05]))
            if v == last:
                v = (v + 1) % 5
            ks += [v] * int(rng.choice(lengths))
            last = v
        out.append(review5._motion(f"g{seed}_{m}", ks, MAPS))
    return out


@pytest.fixture(scope="module")
def dbs(tmp_path_factory):
    """(index, oracle) of two random databases, warmed as a server does."""
    out = []
    for i, db in enumerate((_db(1), _db(2, 60, (1, 2)))):
        ix = open_index(build_index(db, ALPH, tmp_path_factory.mktemp(f"s7gap_{i}") / "idx"))
        ix.warm(freeze=False)
        out.append((ix, Oracle(db, ALPH)))
    yield out
    for ix, _ in out:
        ix.close()


@st.composite
def whole_run_chain(draw, bounded: bool = False):
    """A chain of 2-3 pieces of 1-3 ``v+`` elements (neighbours different) joined by unbounded
    gaps; ``bounded``: some element ``v{m,n}`` or ``v`` instead (then not whole runs)."""
    key = draw(st.sampled_from(["k", "k", "w"]))
    pieces = []
    for _ in range(draw(st.integers(2, 3))):
        vals = [draw(st.integers(0, 4))]
        for _ in range(draw(st.integers(0, 2))):
            vals.append(draw(st.integers(0, 4).filter(lambda v, last=vals[-1]: v != last)))
        els = [f"{MAPS[key][v]}+" for v in vals]
        if bounded and draw(st.booleans()):
            i = draw(st.integers(0, len(els) - 1))
            els[i] = draw(st.sampled_from([f"{MAPS[key][vals[i]]}", f"{MAPS[key][vals[i]]}{{2,3}}"]))
        pieces.append(" ".join(els))
    gaps = [draw(st.sampled_from(["_*", "_*", "_+", "_{2,}"])) for _ in pieces[1:]]
    body = pieces[0] + "".join(f" {g} {p}" for g, p in zip(gaps, pieces[1:]))
    return f"{key}: {body}"


def _answer(searcher, q):
    try:
        return [r.to_json() for r in searcher.search(q, limit=MAX_LIMIT).results]
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)


@settings(max_examples=120, **_SETTINGS)
@given(q=st.one_of(whole_run_chain(), whole_run_chain(bounded=True)), which=st.integers(0, 1))
def test_gap_chains_are_the_oracles(dbs, q, which):
    """Plain chains of single-value pieces started from the index (whole runs through
    ``walk.runs_chain``, others through ``plain_chain``) answer as the oracle."""
    ix, oracle = dbs[which]
    assert _answer(ix, q) == _answer(oracle, q), q


def _spec(ix, q):
    a = compile_query(q, ix.alphabets).atoms[0]
    return a.chain, ix.source.run_arrays(a.key)


def _rows(cm) -> tuple:
    return (cm.motion.tolist(), cm.start.tolist(), cm.end.tolist(), cm.score.tolist(),
            [(p, s.tolist(), e.tolist()) for p, s, e in cm.elements])


@settings(max_examples=120, **_SETTINGS)
@given(q=whole_run_chain(), which=st.integers(0, 1))
def test_runs_chain_is_plain_chain(dbs, q, which):
    """``walk.runs_chain`` makes ``plain_chain``'s rows from the same occurrences: motions,
    starts, ends, bit-identical scores, element and gap spans."""
    ix, _ = dbs[which]
    spec, ra = _spec(ix, q)
    assert spec.whole_runs is not None and chain_module.starts_from_index(spec, ra)
    key, occ, ob = chain_module.joined_keys(spec, ra)
    lo, runs, mo, occ64, ob2 = chain_module.joined_starts(spec, ra)
    want = chain_module._match_plain_chain(spec, ra, lo, runs, mo, [occ64, ob2])
    got = chain_module._match_runs_chain(spec, ra, key, occ, ob)
    assert _rows(got) == _rows(want), q


def test_whole_runs_is_only_unbounded_single_values():
    """``ChainSpec.whole_runs``: each piece's run count when every element is ``v+`` with
    neighbours different; None for a bounded element, a set, a repeated value or a tag."""
    alph = {"k": ALPH["k"]}

    def whole(q):
        return compile_query(q, alph).atoms[0].chain.whole_runs

    assert whole("k: 3+ 0+ 2+ _* 0+ 3+").tolist() == [3, 2]
    assert whole("k: 1+ _+ 2+ 1+ _{2,} 4+").tolist() == [1, 2, 1]
    for q in ("k: 3 0+ _* 1+", "k: 3{2,} 0+ _* 1+", "k: [1 2]+ _* 1+", "k: 3+ 3+ _* 1+", "k: 3+ $a _* 1+",
              "k: (3~1)+ _* 1+"):
        assert whole(q) is None, q


def _key_index(seed: int, size: int, motions: int = 200):
    """A key's suffix index over random motions of ``size`` symbols (0..60 runs each)."""
    rng = np.random.default_rng(seed)
    seqs = []
    for _ in range(motions):
        runs = rng.integers(0, size, int(rng.integers(0, 61)))
        seqs.append(np.repeat(runs, rng.integers(1, 4, len(runs))))
    offsets = np.r_[0, np.cumsum([len(s) for s in seqs])].astype(np.int64)
    sym = np.concatenate(seqs).astype(np.int16) if seqs else np.zeros(0, np.int16)
    return suffix.build_key_index(sym, offsets, size)


def _walked(sx, factor) -> list:
    """``ranges`` as the trie walk answers it (the path a factor of sets takes)."""
    lo, hi, _, _, fin = sx._walk_nodes(factor, suffix.MAX_STATES)
    return suffix._merge(list(zip(lo[fin].tolist(), hi[fin].tolist())))


@pytest.mark.parametrize("size", [2, 5, 16, 17, 64, 65, 300])
def test_exact_ranges_are_the_trie_walks(size):
    """A factor of single values (neighbours different), looked up from the two- and
    three-run tables (both up to 16 symbols, the first up to 64, neither above: counts and
    binary search), is the trie walk's range; symbols outside the alphabet occur nowhere."""
    sx = _key_index(size, size)
    b2, b3 = sx.grams
    assert len(b2) == (size * (size + 1) if size <= suffix.GRAM2_MAX_SIZE else 0)
    assert len(b3) == (size * size * (size + 1) if size <= suffix.GRAM3_MAX_SIZE else 0)
    rng = np.random.default_rng(size)
    found = 0
    text = np.asarray(sx.text).astype(np.int64)
    for _ in range(400):
        k = int(rng.integers(2, 7))
        if rng.random() < 0.5:  # runs read off the text (present, unless cut by a separator)
            at = int(sx.sa[int(rng.integers(0, len(sx.sa)))])
            f = [c for c in text[at:at + k].tolist() if c < size] or [0, 1]
            f = f if len(f) > 1 else f + [(f[0] + 1) % size]
        else:  # random runs, some outside the alphabet, repeated neighbours (the walk's case)
            f = [int(rng.integers(0, size + 2))]
            while len(f) < k:
                c = int(rng.integers(0, size))
                if c != f[-1] or rng.random() < 0.1:
                    f.append(c)
        factor = tuple(frozenset((c,)) for c in f)
        got = sx.ranges(factor)
        assert got == _walked(sx, factor), f
        found += bool(got)
    assert found > 50  # (the factors are not all absent)


def test_joined_rows_are_the_occurrences_in_motions_holding_every_factor():
    """``suffix.joined_rows`` lists each factor's occurrences (run bounds applied) in the
    motions holding every factor, in any order: the brute-force intersection of
    ``occurrence_rows``' lists, for every listing order."""
    sx = _key_index(7, 5, 300)
    sa, rl, sam = sx.sa, sx.run_len, sx.sa_motion
    none = np.zeros(0, dtype=np.int64)
    nof = np.zeros(0, dtype=bool)
    rng = np.random.default_rng(3)
    for trial in range(60):
        factors = []
        for _ in range(int(rng.integers(2, 4))):
            f = [int(rng.integers(0, 5))]
            while len(f) < int(rng.integers(1, 4)):
                c = int(rng.integers(0, 5))
                if c != f[-1]:
                    f.append(c)
            factors.append(tuple(frozenset((c,)) for c in f))
        bounds = [(np.array([1] * len(f), dtype=np.int64), np.array([2] * len(f), dtype=np.int64))
                  if rng.random() < 0.3 else None for f in factors]
        lists = []
        for f, b in zip(factors, bounds):
            rs = sx.ranges(f)
            lo, hi = np.array([r[0] for r in rs], np.int64), np.array([r[1] for r in rs], np.int64)
            least, most = (none, none) if b is None else b
            keys = suffix.occurrence_rows(sa, rl, sam, lo, hi, least, most, suffix.LEN_CAP, nof, nof, True)
            lists.append((rs, keys))
        common = set.intersection(*[set((k & 0xFFFFFFFF).tolist()) for _, k in lists])
        want = [sorted(int(k) for k in keys if int(k) & 0xFFFFFFFF in common) for _, keys in lists]
        lo = np.array([r[0] for rs, _ in lists for r in rs], np.int64)
        hi = np.array([r[1] for rs, _ in lists for r in rs], np.int64)
        rp = np.r_[0, np.cumsum([len(rs) for rs, _ in lists])].astype(np.int64)
        least = np.array([x for b in bounds if b is not None for x in b[0]], np.int64)
        most = np.array([x for b in bounds if b is not None for x in b[1]], np.int64)
        bp = np.r_[0, np.cumsum([0 if b is None else len(b[0]) for b in bounds])].astype(np.int64)
        order = rng.permutation(len(factors)).astype(np.int64)
        key, pos, ob = suffix.joined_rows(sa, rl, sam, lo, hi, rp, least, most, bp, order,
                                          sx.n_motions, suffix.LEN_CAP)
        assert sorted(key.tolist()) == want[0], trial
        assert ob[0] == ob[1] == 0 and ob[-1] == len(pos)
        for i in range(1, len(factors)):
            assert sorted(pos[ob[i]:ob[i + 1]].tolist()) == sorted(k >> 32 for k in want[i]), (trial, i)


def test_warm_compiles_the_new_kernels(dbs):
    """``Index.warm`` compiled (or loaded) every kernel these paths run, for the index's own
    arrays: gap queries after it add no signature."""
    from index.query import walk

    ix, _ = dbs[0]
    kernels = [walk.runs_chain, walk.marked_keys, walk.marked_runs, suffix.joined_rows, suffix._exact_range,
               suffix._gram_bounds]
    before = [len(k.signatures) for k in kernels]
    for q in ("k: 0+ 1+ _* 2+ 0+", "k: 0+ 1+ 2+ _+ 1+ _{2,} 3+", "w: 254+ 255+ _* 253+", "k: 0 1+ _* 2+"):
        ix.clear_caches()
        assert ix.search(q, limit=10).total >= 0
    assert [len(k.signatures) for k in kernels] == before
    assert all(k.signatures for k in kernels[:1] + kernels[3:])


_rank_rows = st.lists(st.tuples(st.sampled_from([0.0, -0.0, 0.125, 0.5, 0.5, 1.0, 0.333333]), st.integers(0, 3),
                                st.integers(0, 6), st.integers(0, 4)), max_size=80)


@settings(max_examples=300, **_SETTINGS)
@given(rows=_rank_rows, k=st.integers(0, 90))
def test_rank_rows_is_lexsorts_order(rows, k):
    """``walk.rank_rows`` (a heap of the ``k`` best, ``_chain_rows``' ranking) gives the first
    ``k`` rows of ``np.lexsort((start, motion, start - end, neg))``: ties in score, length,
    motion and start (-0.0 and 0.0 equal) kept in row order."""
    from index.query.walk import rank_rows

    score = np.array([r[0] for r in rows], dtype=np.float64)
    motion = np.array([r[1] for r in rows], dtype=np.int64)
    start = np.array([r[2] for r in rows], dtype=np.int64)
    end = start + np.array([r[3] for r in rows], dtype=np.int64)
    neg = -score.round(6)
    want = np.lexsort((start, motion, start - end, neg))[:k]
    assert rank_rows(neg, start, end, motion, k).tolist() == want.tolist()


def test_pages_are_the_ranked_list_cut(dbs):
    """Every page (offset, limit) of a chain atom is the full ranked list's slice."""
    ix, _ = dbs[0]
    for q in ("k: 0+ 1+ _* 2+", "k: 1+ _* 0+", "k: [0 1]+ 2+"):
        full = [r.to_json() for r in ix.search(q, limit=MAX_LIMIT).results]
        assert len(full) > 20, q
        for offset, limit in ((0, 1), (0, 7), (3, 5), (10, 100), (len(full) - 2, 10), (len(full) + 3, 4), (5, 0)):
            page = [r.to_json() for r in ix.search(q, offset=offset, limit=limit).results]
            assert page == full[offset:offset + limit], (q, offset, limit)


@pytest.mark.parametrize("n, dtype", [(10, np.int32), ((2 << 20) // 4 + 3, np.int32), ((3 << 20) // 8, np.int64)])
def test_huge_empty_is_an_ordinary_array(n, dtype):
    """``chain.huge_empty``: an array of the shape and dtype asked for, writable, C-contiguous
    and (when map-backed) 2 MB-aligned, whose writes read back; small ones are plain arrays."""
    a = chain_module.huge_empty(n, dtype)
    assert a.shape == (n,) and a.dtype == np.dtype(dtype) and a.flags.writeable and a.flags.c_contiguous
    if a.nbytes >= chain_module.HUGE_MIN_BYTES and a.base is not None:
        assert a.ctypes.data % (2 << 20) == 0
    a[:] = np.arange(n) % 1000
    assert np.array_equal(a, np.arange(n) % 1000)

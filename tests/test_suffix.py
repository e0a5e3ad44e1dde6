"""The per-key suffix index: suffix array, LCP and factor lookup against brute force."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from index.suffix import build_key_index, lcp_array, run_lengths, suffix_array


def random_db(rng: np.random.Generator, sigma: int, motions: int, max_len: int, run_p: float = 0.5):
    """Symbols of ``motions`` motions with runs (each keyframe repeats the last with run_p)."""
    lens = rng.integers(1, max_len + 1, size=motions)
    n = int(lens.sum())
    fresh = rng.integers(0, sigma, size=n)
    keep = rng.random(n) < run_p
    sym = fresh.copy()
    for i in range(1, n):  # small test data: a loop is clearest
        if keep[i]:
            sym[i] = sym[i - 1]
    return sym.astype(np.int16), np.r_[0, np.cumsum(lens)].astype(np.int64)


def suffixes(ix):
    """Every indexed suffix as a tuple of run symbols up to its motion's separator."""
    out = []
    for p in ix.sa:
        q = int(p)
        while ix.text[q] != ix.sep:
            q += 1
        out.append(tuple(int(x) for x in ix.text[p:q]))
    return out


def contains(seq, factor) -> bool:
    """Keyframe-level: some window of seq has seq[i + j] in factor[j] for all j."""
    m = len(factor)
    return any(all(seq[i + j] in factor[j] for j in range(m)) for i in range(len(seq) - m + 1))


def contains_runs(runs, factor) -> bool:
    """Run-level: runs from some start, each absorbing >= 1 consecutive factor elements."""

    def go(i: int, j: int) -> bool:
        if i == len(runs):
            return False
        t = j
        while t < len(factor) and runs[i] in factor[t]:
            t += 1
            if t == len(factor) or go(i + 1, t):
                return True
        return False

    return any(go(i, 0) for i in range(len(runs)))


def test_suffix_array_sorts_distinct_suffixes(rng):
    text = rng.integers(0, 3, size=500)
    text = np.r_[text, 1000]  # a unique last symbol makes every suffix distinct
    sa = suffix_array(text)
    want = sorted(range(len(text)), key=lambda i: tuple(text[i:]))
    assert sa.tolist() == want


def test_suffix_array_handles_long_repeats():
    text = np.r_[np.tile([0, 1, 2, 1], 300), 5]
    sa = suffix_array(text)
    assert sa.tolist() == sorted(range(len(text)), key=lambda i: tuple(text[i:]))


@pytest.mark.parametrize("sigma", [2, 5, 300])
def test_index_sa_and_lcp_match_brute_force(rng, sigma):
    sym, off = random_db(rng, sigma, motions=40, max_len=60)
    ix = build_key_index(sym, off, sigma)
    suf = suffixes(ix)
    assert suf == sorted(suf, key=lambda s: s + (10**9,))  # shorter (ended) suffix sorts last
    lcp = [0] + [next(k for k in range(10**6) if k >= min(len(a), len(b)) or a[k] != b[k])
                 for a, b in zip(suf[:-1], suf[1:])]
    assert ix.lcp.tolist() == np.minimum(lcp, 255).tolist()
    assert ix.text.dtype == (np.uint8 if sigma < 255 else np.uint16)


def test_lcp_is_capped_and_stops_at_motion_end():
    text = np.r_[np.zeros(600), 255, np.zeros(300), 255].astype(np.uint8)
    seps = np.array([600, 901])
    sa = np.array([601, 0], dtype=np.int32)  # two all-zero suffixes, lengths 300 and 600
    assert lcp_array(text, sa, seps).tolist() == [0, 255]
    assert lcp_array(text, sa, seps, cap=1000).tolist()[1] == 255  # never wraps the byte
    assert lcp_array(text, sa, seps, cap=100).tolist()[1] == 100
    short = np.array([0, 601], dtype=np.int32)
    assert lcp_array(text, short, seps).tolist()[1] == 255


def test_run_lengths_split_at_motion_starts():
    sym = np.array([3, 3, 3, 1, 1, 3, 3])
    run_sym, run_starts, mro = run_lengths(sym, np.array([0, 4, 7]))
    assert run_sym.tolist() == [3, 1, 1, 3]
    assert run_starts.tolist() == [0, 3, 4, 5]
    assert mro.tolist() == [0, 2, 4]


def test_no_factor_spans_two_motions():
    sym = np.array([0, 0, 1, 2, 2, 3], dtype=np.int16)
    ix = build_key_index(sym, np.array([0, 3, 6]), 4)
    assert ix.motions([frozenset({1}), frozenset({2})]).tolist() == []
    assert ix.motions([frozenset({0}), frozenset({1})]).tolist() == [0]
    assert ix.motions([frozenset({2}), frozenset({3})]).tolist() == [1]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 6), sigma=st.integers(2, 6),
       max_states=st.sampled_from([1, 4, 512]))
def test_motions_are_the_run_level_matches(seed, m, sigma, max_states):
    rng = np.random.default_rng(seed)
    sym, off = random_db(rng, sigma, motions=25, max_len=30)
    ix = build_key_index(sym, off, sigma)
    factor = [frozenset(rng.choice(sigma, size=rng.integers(1, 3), replace=False).tolist())
              for _ in range(m)]
    got = set(ix.motions(factor, max_states=max_states, max_fraction=1.0).tolist())
    assert got <= set(ix.motions(factor, max_states=max_states).tolist())  # the default may widen
    exact = {i for i in range(len(off) - 1) if contains(sym[off[i]:off[i + 1]].tolist(), factor)}
    run_level = set()
    for i in range(len(off) - 1):
        runs = run_lengths(sym[off[i]:off[i + 1]], np.array([0, off[i + 1] - off[i]]))[0]
        if contains_runs(runs.tolist(), factor):
            run_level.add(i)
    assert exact <= got  # the index never loses a match
    if max_states == 512:
        assert got == run_level  # and proposes exactly the run-level candidates
    else:
        assert run_level <= got
    # with run lengths checked, single-keyframe factors are found exactly
    kf = ix.keyframe_hits(factor, max_states=max_states, max_fraction=1.0)
    kf = set(np.unique(kf).tolist()) if kf is not None else set(range(len(off) - 1))
    assert exact <= kf <= run_level if max_states == 512 else exact <= kf
    if max_states == 512:
        assert kf == exact


def test_keyframe_hits_respect_run_lengths():
    # runs: motion 0 = 2x0 3x1 1x0, motion 1 = 1x0 1x1 5x0
    sym = np.array([0, 0, 1, 1, 1, 0, 0, 1, 0, 0, 0, 0, 0], dtype=np.int16)
    ix = build_key_index(sym, np.array([0, 6, 13]), 2)
    f = lambda *s: [frozenset({v}) for v in s]  # noqa: E731
    ids = lambda factor: sorted(set(ix.keyframe_hits(factor, max_fraction=1.0).tolist()))  # noqa: E731
    assert ids(f(0, 1, 1, 1, 0)) == [0]  # the middle run must be exactly three long
    assert ids(f(0, 1, 0)) == [1]
    assert ids(f(1, 1, 1, 1)) == []
    assert ids(f(0, 0, 0, 0, 0)) == [1]
    assert ix.run_len.tolist() == [2, 3, 1, 0, 1, 1, 5, 0]


def test_empty_factor_and_unknown_symbols(rng):
    sym, off = random_db(rng, 4, motions=10, max_len=10)
    ix = build_key_index(sym, off, 4)
    assert ix.motions([]).tolist() == list(range(10))
    assert ix.motions([frozenset({7})]).tolist() == []


def test_symbols_outside_alphabet_are_refused():
    with pytest.raises(ValueError, match="outside"):
        build_key_index(np.array([0, 5]), np.array([0, 2]), 4)


def _reference_intersection(hits, n):
    """The numpy intersection the engine used before ``index.query.sets``."""
    hits = sorted(hits, key=len)
    out = np.unique(np.asarray(hits[0], dtype=np.int64))
    for h in hits[1:]:
        mask = np.zeros(n, dtype=bool)
        mask[h] = True
        out = out[mask[out]]
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 5000), k=st.integers(1, 6),
       big=st.booleans(), dtype=st.sampled_from(["uint16", "uint32", "int64"]))
def test_compiled_intersection_equals_numpy(seed, n, k, big, dtype):
    """``intersect_hits`` / ``keep_members`` / ``sorted_unique`` (compiled past a few
    thousand ids) == numpy's bitmap intersection, on repeated, unsorted ids of every dtype
    the index holds, small and large (both code paths), with and without common ids."""
    from index.query.sets import SMALL, as_bitmap, intersect_hits, keep_members, sorted_unique

    rng = np.random.default_rng(seed)
    size = SMALL * 3 if big else 50
    hits = [rng.integers(0, n, rng.integers(0, size)).astype(dtype) for _ in range(k)]
    got = intersect_hits(hits, n)
    assert got.dtype == np.int64
    assert np.array_equal(got, _reference_intersection(hits, n))
    # some (or all) of the arrays as bitmaps, as the engine caches wide factors
    mixed = [as_bitmap(h, n) if rng.random() < 0.5 else h for h in hits]
    assert np.array_equal(intersect_hits(mixed, n), got)
    assert np.array_equal(intersect_hits([as_bitmap(h, n) for h in hits], n), got)
    ids0 = np.unique(hits[0].astype(np.int64))
    assert np.array_equal(keep_members(ids0, as_bitmap(hits[-1], n), n), keep_members(ids0, hits[-1], n))
    assert np.array_equal(sorted_unique(hits[0], n), np.unique(hits[0].astype(np.int64)))
    ids = np.unique(rng.integers(0, n, size)).astype(np.int64)
    want = ids[np.isin(ids, hits[-1])]
    assert np.array_equal(keep_members(ids, hits[-1], n), want)


def _reference_walk(ix, factor, max_states):
    """The trie walk as it was in Python (bisect over ``text[sa[i] + depth]``, a scan of
    LCPs in small nodes), the oracle of the compiled ``KeySuffixIndex._walk``."""
    from bisect import bisect_left, bisect_right

    class CharAt:
        def __init__(self, depth):
            self.depth = depth

        def __getitem__(self, i):
            return int(ix.text[ix.sa[i] + self.depth])

    def children(lo, hi, depth, symbols):
        if hi - lo <= 64 and depth < 255:
            cuts = np.flatnonzero(np.asarray(ix.lcp[lo + 1:hi]) == depth) + lo + 1
            bounds = [lo, *cuts.tolist(), hi]
            for a, b in zip(bounds[:-1], bounds[1:]):
                c = int(ix.text[ix.sa[a] + depth])
                if c in symbols:
                    yield c, a, b
            return
        for c in symbols:
            if c >= ix.sep:
                continue
            a = bisect_left(CharAt(depth), c, lo, hi)
            b = bisect_right(CharAt(depth), c, a, hi)
            if a < b:
                yield c, a, b

    def absorb(pos, c, lo, hi, counts, out, done):
        p = pos + 1
        while True:
            if p == len(factor):
                done.append((lo, hi, counts + (p - pos,)))
                return
            out.append((lo, hi, p, counts + (p - pos,)))
            if c not in factor[p]:
                return
            p += 1

    if not factor:
        return [(0, len(ix.sa), ())]
    sets = [sorted(s) for s in factor]
    done, states = [], []
    for c in sets[0]:
        if 0 <= c < len(ix.counts) - 1 and ix.counts[c] < ix.counts[c + 1]:
            absorb(0, c, int(ix.counts[c]), int(ix.counts[c + 1]), (), states, done)
    depth = 1
    while states:
        if len(states) > max_states:
            done.extend((lo, hi, counts) for lo, hi, _, counts in states)
            break
        nxt = []
        for lo, hi, pos, counts in states:
            for c, a, b in children(lo, hi, depth, sets[pos]):
                absorb(pos, c, a, b, counts, nxt, done)
        states = nxt
        depth += 1
    return done


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(0, 7), sigma=st.integers(2, 12),
       max_states=st.sampled_from([1, 3, 64, 4096]), width=st.integers(1, 4), runs=st.floats(0.0, 0.9))
def test_compiled_trie_walk_equals_the_python_walk(seed, m, sigma, max_states, width, runs):
    """The compiled walk finds the same nodes, with the same absorbed counts, in the same
    order, as the Python walk it replaced: wide and narrow sets, repeated symbols (a run
    absorbing several elements), the state cap, symbols outside the alphabet."""
    rng = np.random.default_rng(seed)
    sym, off = random_db(rng, sigma, motions=30, max_len=40, run_p=runs)
    ix = build_key_index(sym, off, sigma)
    factor = [frozenset(rng.choice(sigma + 1, size=min(width, sigma + 1), replace=False).tolist())
              for _ in range(m)]
    assert ix._walk(factor, max_states) == _reference_walk(ix, factor, max_states)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(0, 5), cap_p=st.sampled_from([0.0, 0.3]))
def test_compiled_length_check_equals_numpy(seed, k, cap_p):
    """``_length_checked`` (keyframe_hits' run-length check, compiled) keeps exactly the
    suffixes the array formula keeps, stored lengths of 255 (255 or more) included."""
    from index.suffix import LEN_CAP, _length_checked

    rng = np.random.default_rng(seed)
    n = 200
    run_len = np.where(rng.random(n + 8) < cap_p, LEN_CAP, rng.integers(0, 5, n + 8)).astype(np.uint8)
    sa = rng.integers(0, n, 60).astype(np.int32)
    sa_motion = rng.integers(0, 70_000, 60).astype(np.uint32)
    counts = rng.choice([1, 2, 3, 4, 255, 300], size=k).astype(np.int64)
    lo, hi = sorted(rng.integers(0, 61, 2).tolist())
    pos = sa[lo:hi].astype(np.int64)
    ok = np.ones(len(pos), dtype=bool)
    for i, c in enumerate(counts):
        length = run_len[pos + i]
        if 0 < i < k - 1:
            ok &= (length == c) | ((length == LEN_CAP) & (c >= LEN_CAP))
        else:
            ok &= (length >= c) | (length == LEN_CAP)
    got = _length_checked(sa, run_len, sa_motion, lo, hi, counts, LEN_CAP)
    assert got.dtype == sa_motion.dtype and got.tolist() == sa_motion[lo:hi][ok].tolist()


def test_text_positions_past_int32_are_refused_counting_the_separators(monkeypatch):
    """The int32 suffix array holds text positions: runs plus one separator per motion. A
    key of 6 runs in 3 motions has 9 positions: refused under a limit of 8, built under 9."""
    import index.suffix as suffix

    symbols = np.array([0, 1, 0, 1, 2, 2, 1], dtype=np.int64)  # runs: 0 1 | 0 1 | 2 1
    offsets = np.array([0, 2, 4, 7], dtype=np.int64)
    monkeypatch.setattr(suffix, "MAX_TEXT_POSITIONS", 8)
    with pytest.raises(ValueError, match="6 runs in 3 motions, 9 text positions"):
        build_key_index(symbols, offsets, 3)
    monkeypatch.setattr(suffix, "MAX_TEXT_POSITIONS", 9)
    assert len(build_key_index(symbols, offsets, 3).sa) == 6

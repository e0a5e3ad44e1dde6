"""Review of session 7's engine changes (9b08445..): prepared atoms (``index.query.prepared``
through ``Index.prepared_best``), gap atoms of whole runs from the
index (``walk.runs_chain``, ``suffix.joined_rows``, ``KeySuffixIndex.grams``), the page order's
compiled heap (``walk.rank_rows``), the one-pass ``chain_spec``, huge-page run starts
(``chain.huge_empty``) and the deep descent's dense automaton (``index.query.deep``).

Everything is held to the brute-force oracle (``index.oracle.Oracle``) or to the path it
replaced, on databases made here: empty and one-keyframe motions, one-motion databases,
categorical names that look like keywords, alphabets of 2 to 300 symbols (uint8 and uint16
run text), texts with odd spacing, Unicode digits, leading zeros, huge integers, bands wider
than the alphabet and 32+ elements; pages with limits, offsets and totals; spent budgets and
adversarial queries that must end within their budget."""
from __future__ import annotations

import mmap
import tempfile
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import index.engine as engine_module
import index.query.chain as chain
import index.query.deep as deep
from index import fuse
from index.build import build_index
from index.engine import MAX_LIMIT, open_index
from index.fuse import AtomError, fuse_search, motion_keyframes
from index.oracle import Oracle
from index.query import QueryLimitError, QueryTimeout
from index.query.walk import rank_rows
from keys.alphabet import Alphabet
from keys.sequence import KeySequence, MotionKeys

#: categorical names that look like keywords, ranges or other keys' values
NAMES = ("LF", "ANDx", "a.b", "N-1", "x_1", "OR_", "still", "BF")
#: prepared keys: categorical, 2, 4, 10 and 300 symbols (uint16 run text)
P_ALPH = {"cat": Alphabet.categorical(NAMES), "two": Alphabet(0.0, 1.0, 1.0), "four": Alphabet(0.0, 3.0, 1.0),
          "ten": Alphabet(0.0, 9.0, 1.0), "wide": Alphabet(0.0, 299.0, 1.0)}
#: gap keys: around the gram tables' limits (10/11 five-run, 16/17 three- and four-run, 64/65 two-run) and uint16
G_SIZES = {"a2": 2, "a3": 3, "a10": 10, "a11": 11, "a16": 16, "a17": 17, "a64": 64, "a65": 65, "a255": 255, "a300": 300}
G_ALPH = {k: Alphabet(0.0, float(n - 1), 1.0) for k, n in G_SIZES.items()}
ARABIC = "٠١٢٣٤٥٦٧٨٩"


def _prepared_db(seed: int, motions: int) -> list[MotionKeys]:
    """Random motions (some empty or one keyframe) of every P_ALPH key."""
    rng = np.random.default_rng(seed)
    out = []
    for m in range(motions):
        n = int(rng.choice([0, 1, 2, 40])) if rng.random() < 0.3 else int(rng.integers(1, 30))
        frames = np.cumsum(rng.integers(1, 5, size=n)).astype(np.int64) - 1
        seqs = {}
        for key, a in P_ALPH.items():
            fresh = rng.integers(0, a.size if key != "wide" else 4, size=n)
            if key == "wide":
                fresh = fresh + 296 * (fresh == 3)  # 0, 1, 2, 299
            keep = rng.random(n) < rng.choice([0.2, 0.6, 0.9])
            if n:
                keep[0] = False
            idx = np.maximum.accumulate(np.where(keep, 0, np.arange(n))) if n else np.zeros(0, np.int64)
            seqs[key] = KeySequence(key, frames, frames / 30.0, fresh[idx].astype(np.int16))
        out.append(MotionKeys(f"p{seed}_{m}", float(frames[-1] + 1) / 30.0 if n else 0.1, 30.0, seqs, f"p/{m}"))
    return out


def _gap_db(seed: int, motions: int) -> tuple[list[MotionKeys], dict]:
    """Random motions of every G_SIZES key, each key drawing runs of a few of its values (its
    highest one among them: 254 is an ordinary value of the uint8 text, 299 of uint16), runs
    of 1-3 keyframes and now and then 256 (past the stored 255 cap); and the values used."""
    rng = np.random.default_rng(seed)
    pal = {k: sorted({int(x) for x in rng.choice(n, size=min(n, int(rng.integers(2, 6))), replace=False)} | {n - 1})
           for k, n in G_SIZES.items()}
    out = []
    for m in range(motions):
        n = int(rng.choice([0, 1, 3, 80])) if rng.random() < 0.3 else int(rng.integers(1, 50))
        frames = np.arange(n, dtype=np.int64) * 2
        seqs = {}
        for key in G_SIZES:
            p, vals, last = pal[key], [], -1
            while len(vals) < n:
                v = int(rng.choice(p))
                if v == last:
                    continue
                vals += [v] * int(rng.choice([1, 1, 2, 3, 256] if rng.random() < 0.05 else [1, 1, 2, 3]))
                last = v
            seqs[key] = KeySequence(key, frames, frames / 30.0, np.array(vals[:n], dtype=np.int16))
        out.append(MotionKeys(f"g{seed}_{m}", max(n, 1) * 2 / 30.0, 30.0, seqs, f"g/{m}"))
    return out, pal


def _open(db, alph, warm=True):
    ix = open_index(build_index(db, alph, tempfile.mkdtemp(prefix="r7") + "/idx"))
    if warm:
        ix.warm(freeze=False)
    return ix


@pytest.fixture(scope="module")
def p_dbs():
    """(index, oracle) pairs: 12 and 30 motions (prepared), one motion (general path only)."""
    fuse.warm()
    out = []
    for seed, n in ((70, 12), (71, 30), (72, 1)):
        db = _prepared_db(seed, n)
        out.append((_open(db, P_ALPH), Oracle(db, P_ALPH)))
    yield out
    for ix, _ in out:
        ix.close()


@pytest.fixture(scope="module")
def g_dbs():
    """(index, oracle, values per key): warmed (gram tables built), not warmed (the tables
    built by the first query), one motion."""
    out = []
    for seed, n, warm in ((80, 25, True), (81, 40, False), (82, 1, True)):
        db, pal = _gap_db(seed, n)
        out.append((_open(db, G_ALPH, warm), Oracle(db, G_ALPH), pal))
    yield out
    for ix, _, _ in out:
        ix.close()


def _call(fn):
    try:
        return fn()
    except Exception as exc:  # noqa: BLE001 (errors are compared by type)
        return (type(exc).__name__,)


def _same_best(a, b) -> bool:
    if isinstance(a, tuple) or isinstance(b, tuple):
        return a == b
    for f in ("motion", "score", "start", "end", "covered"):
        x, y = getattr(a, f), getattr(b, f)
        if x.dtype != y.dtype or x.tolist() != y.tolist():
            return False
    rows = np.arange(len(b.motion))[::-1]
    return a.total == b.total and a.results(rows) == b.results(rows) and a.fields(rows) == b.fields(rows)


# -- prepared atoms -------------------------------------------------------------------------

def _number(size: int):
    plain = st.sampled_from([0, 1, 2, 3, size - 1, size, size + 1, 999, 1000, 1001, 10 ** 30])
    return st.tuples(plain, st.sampled_from(["", "0", "00", "arabic"])).map(
        lambda t: "".join(ARABIC[int(c)] for c in str(t[0])) if t[1] == "arabic" else t[1] + str(t[0]))


@st.composite
def odd_text(draw):
    """A text near the prepared shape: mostly of it, now and then just off it."""
    key = draw(st.sampled_from(sorted(P_ALPH) + ["nokey", "AND"]))
    a = P_ALPH.get(key, P_ALPH["ten"])
    name = st.sampled_from(NAMES + ("AND", "OR", "NOT", "WITHIN", "XX", "lf"))
    band = st.tuples(_number(a.size), st.sampled_from(["0", "1", "2", "01", str(a.size), "1000", "1001", "٢"])).map(
        lambda t: f"({t[0]}~{t[1]})")
    element = st.one_of(name, _number(a.size), band) if a.names is None or draw(st.booleans()) else \
        st.sampled_from(NAMES)
    n = draw(st.sampled_from([1, 1, 2, 3, 4, 31, 32, 33]))
    els = [draw(element) + "+" for _ in range(n)]
    sep = draw(st.sampled_from([" "] * 12 + ["  ", "\t", " \u00a0"]))
    text = f"{key}: " + sep.join(els)
    return draw(st.sampled_from([text] * 10 + [text + " ", text.replace(": ", ":", 1), "(" + text + ")"]))


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(text=odd_text(), which=st.integers(0, 2))
def test_prepared_equals_general_and_oracle_on_odd_texts(p_dbs, text, which):
    ix, oracle = p_dbs[which]
    got = _call(lambda: ix.prepared_best(text))
    general = _call(lambda: ix.general_motion_best(text))
    assert got is None or _same_best(got, general), text
    assert _same_best(general, _call(lambda: oracle.motion_best(text))), text


@pytest.mark.parametrize("text, is_prepared", [
    ("ten: ٣+", True), ("ten: ٣+ (٣~١)+", True), ("ten: 0003+ (03~01)+", True), ("ten: (3~0)+", True),
    ("ten: (3~50)+ (0~1000)+", True), ("ten: (3~1001)+", False), ("ten: 10+", False), ("ten: " + "1" * 4000 + "+", False),
    ("cat: ANDx+ a.b+ N-1+ OR_+", True), ("cat: AND+", False), ("cat: LF..BF+", False), ("cat: 1+", False),
    ("cat: (1~1)+", False), ("ten: LF+", False), ("wide: (299~0)+ (0~299)+ 299+", True), ("wide: 300+", False),
    ("ten: " + " ".join(["(5~5)+"] * 32), True), ("ten: " + " ".join(["1+"] * 33), False), ("two: 0+ 1+ 0+", True),
])
def test_prepared_edge_texts(p_dbs, text, is_prepared):
    ix, oracle = p_dbs[0]
    got = _call(lambda: ix.prepared_best(text))
    assert (got is not None) == is_prepared
    general = _call(lambda: ix.general_motion_best(text))
    if got is not None:
        assert _same_best(got, general)
    assert _same_best(general, _call(lambda: oracle.motion_best(text)))


def _fused(searcher, atoms, limit, kf, general=False):
    cls = type(searcher)
    old = getattr(cls, "prepared_best", None)
    if general and old is not None:
        cls.prepared_best = lambda self, q, time_budget_s=None: None
    try:
        p = fuse_search(searcher, atoms, limit=limit, atom_limit=10_000, keyframes=kf, ranking=True)
        return ([r.to_json() for r in p.results], p.total, {k: v.tolist() for k, v in p.stats["ranking"].items()},
                p.stats["rank_keys"], p.stats["atom_totals"])
    except AtomError as exc:
        return ("AtomError", exc.atom, type(exc.cause).__name__)
    finally:
        if general and old is not None:
            cls.prepared_best = old


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(atoms=st.lists(odd_text(), min_size=1, max_size=3), which=st.integers(0, 2),
       limit=st.sampled_from([1, 3, 10, 100]))
def test_fused_search_index_equals_oracle_and_general(p_dbs, atoms, which, limit):
    ix, oracle = p_dbs[which]
    kf = motion_keyframes(ix)
    got = _fused(ix, atoms, limit, kf)
    assert got == _fused(ix, atoms, limit, kf, general=True)
    assert got == _fused(oracle, atoms, limit, kf)


@pytest.mark.parametrize("budget", [0.0, -1.0, 1e-9])
def test_a_spent_budget_times_out_on_index_and_oracle(p_dbs, budget):
    for s in p_dbs[0]:
        with pytest.raises(AtomError) as err:
            fuse_search(s, ["ten: 3+ 4+", "cat: LF+"], time_budget_s=budget)
        assert err.value.atom == 0 and isinstance(err.value.cause, QueryTimeout)


# -- gap atoms of whole runs, from the index ------------------------------------------------

_GAPS = [" _* ", " _+ ", " _{2,} ", " _{3,} ", " _* _ ", " _ _* ", " _{1,} _* "]


@st.composite
def gap_query(draw, pal):
    key = draw(st.sampled_from(sorted(G_SIZES)))
    vals = pal[key] + [G_SIZES[key] - 2]
    pieces = []
    for _ in range(draw(st.integers(1, 4))):
        els, prev = [], None
        for _ in range(draw(st.integers(1, 4))):
            v = draw(st.sampled_from(vals))
            if v == prev and draw(st.integers(0, 9)):  # (equal neighbours now and then: not whole runs)
                v = draw(st.sampled_from(vals))
            form = draw(st.sampled_from(["{}+"] * 12 + ["({}~0)+", "[{}]+", "{}..{}+", "{}", "{}{{2,}}", "{}{{1,2}}"]))
            els.append(form.format(v, v) if form == "{}..{}+" else form.format(v))
            prev = v
        pieces.append(" ".join(els))
    body = pieces[0] + "".join(draw(st.sampled_from(_GAPS)) + p for p in pieces[1:])
    return f"{key}: {draw(st.sampled_from(['', '', '_* ', '_+ ']))}{body}{draw(st.sampled_from(['', '', ' _*', ' _+']))}"


def _page(s, q, limit, offset):
    try:
        p = s.search(q, limit=limit, offset=offset)
        return p.total, [r.to_json() for r in p.results]
    except Exception as exc:  # noqa: BLE001
        return (type(exc).__name__,)


def _index_paths(mp):
    """Every index path taken on these small keys: no scan of every motion, anchors always."""
    mp.setattr(engine_module, "SCAN_ALL_RUNS", -1)
    mp.setattr(chain, "ANCHOR_MIN_RUNS", 0)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data(), which=st.integers(0, 2), limit=st.sampled_from([1, 2, 5, MAX_LIMIT]),
       offset=st.sampled_from([0, 0, 1, 3]))
def test_gap_atoms_equal_the_oracle(g_dbs, data, which, limit, offset):
    ix, oracle, pal = g_dbs[which]
    q = data.draw(gap_query(pal))
    with pytest.MonkeyPatch.context() as mp:
        _index_paths(mp)
        got = _page(ix, q, limit, offset)
    assert got == _page(oracle, q, limit, offset), q


@pytest.mark.parametrize("q", [
    "a17: 16+ 0+ _* 16+", "a16: 15+ _* 15+ _* 15+", "a65: 64+ _+ 64+", "a300: 299+ _{2,} 299+ _* 299+",
    "a255: 254+ _* 254+", "a2: 0+ 1+ 0+ _* 1+ 0+ 1+", "a2: 1+ _* 1+ _* 1+ _* 1+",
])
def test_gap_atoms_at_the_gram_tables_edges(g_dbs, q):
    for ix, oracle, _ in g_dbs:
        with pytest.MonkeyPatch.context() as mp:
            _index_paths(mp)
            got = [_page(ix, q, lim, off) for lim, off in ((MAX_LIMIT, 0), (1, 0), (2, 3))]
        assert got == [_page(oracle, q, lim, off) for lim, off in ((MAX_LIMIT, 0), (1, 0), (2, 3))], q


# -- tolerance atoms: the deep descent's automaton ------------------------------------------

@st.composite
def tol_query(draw, pal):
    key = draw(st.sampled_from(sorted(G_SIZES)))
    size, vals = G_SIZES[key], pal[key]
    els = []
    for i in range(draw(st.integers(1, 6))):
        v = draw(st.sampled_from(vals))
        kind = draw(st.integers(0, 3))
        t = (f"({v}~{draw(st.sampled_from([0, 1, 2, size // 3 + 1, size]))})" if kind < 2 else
             f"{min(v, vals[0])}..{v}" if kind == 2 else "[" + " ".join(map(str, sorted(set(vals[:2] + [v])))) + "]")
        els.append(t + (draw(st.sampled_from(["+", "{2,}"])) if i == 0 else
                        draw(st.sampled_from(["+", "+", "", "{1,2}", "{2,}", "{1,3}"]))))
    return f"{key}: {draw(st.sampled_from(['', '', '_* ']))}{' '.join(els)}{draw(st.sampled_from(['', '', ' _*']))}"


def _tight(fn, which: int):
    """``deep.deep_ranges`` with its bounds tight (its defaults are bound at import)."""
    kw = [{}, dict(max_work=8, scan_below=2, max_live=3, max_depth=3, max_states=4),
          dict(scan_below=0, max_depth=5, max_states=3), dict(scan=False, max_live=1)][which]
    return lambda *a, **k: fn(*a, **{**k, **kw})


@settings(max_examples=160, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data(), which=st.integers(0, 2), tight=st.integers(0, 3), limit=st.sampled_from([1, 3, MAX_LIMIT]))
def test_tolerance_atoms_equal_the_oracle(g_dbs, data, which, tight, limit):
    ix, oracle, pal = g_dbs[which]
    q = data.draw(tol_query(pal))
    with pytest.MonkeyPatch.context() as mp:
        _index_paths(mp)
        if tight:  # every bound of the descent reached: what is kept must stay a superset
            mp.setattr(deep, "deep_ranges", _tight(deep.deep_ranges, tight))
        ix.clear_caches()
        got = _page(ix, q, limit, 0)
        ix.clear_caches()
    assert got == _page(oracle, q, limit, 0), q


@pytest.fixture(scope="module")
def big():
    """Adversarial data: 12 motions of 4,000 keyframes of 0..9 (short runs), and 0..9 * 30 on
    a 300-symbol key."""
    rng = np.random.default_rng(7)
    alph = {"k": Alphabet(0.0, 9.0, 1.0), "w": Alphabet(0.0, 299.0, 1.0)}
    db = []
    for m in range(12):
        frames = np.arange(4000, dtype=np.int64) * 2
        v = rng.integers(0, 10, size=4000)
        seqs = {"k": KeySequence("k", frames, frames / 30.0, v.astype(np.int16)),
                "w": KeySequence("w", frames, frames / 30.0, (v * 30).astype(np.int16))}
        db.append(MotionKeys(f"b{m}", 8000 / 30.0, 30.0, seqs, f"b/{m}"))
    ix = _open(db, alph)
    yield ix
    ix.close()


@pytest.mark.parametrize("q", [
    "k: " + " ".join(["(5~5)+"] * 30),
    "k: " + " ".join(["(5~4){1,3}"] * 30),
    "k: " + " ".join(f"({i % 10}~1){{1,2}}" for i in range(40)),
    "k: (4~4)+ " + " ".join(["[0 1 2 3 4 5 6 7 8]{1,4}"] * 20) + " 9+",
    "k: [0 1]+ 2 [0 1 2]{1,3} 3",
    "w: " + " ".join(["(150~150)+"] * 20),
    "w: " + " ".join(f"({(i * 30) % 300}~40){{1,2}}" for i in range(30)),
    "k: " + " _* ".join(f"{i % 10}+ {(i + 3) % 10}+" for i in range(12)),
])
def test_adversarial_queries_end_within_their_budget(big, q):
    for fn in (lambda: big.search(q, limit=10, time_budget_s=0.3), lambda: big.motion_best(q, time_budget_s=0.3)):
        big.clear_caches()
        t = time.perf_counter()
        try:
            fn()
        except (QueryTimeout, QueryLimitError):
            pass
        assert time.perf_counter() - t < 1.0, q


# -- the page order's heap ------------------------------------------------------------------

@settings(max_examples=300, deadline=None, derandomize=True)
@given(n=st.integers(0, 60), k=st.integers(-2, 70), seed=st.integers(0, 2 ** 32 - 1))
def test_rank_rows_is_lexsort_with_ties(n, k, seed):
    rng = np.random.default_rng(seed)
    neg = -rng.choice([0.0, 0.25, 0.5, 1.0], size=n).round(6)
    neg[rng.random(n) < 0.2] = -0.0  # (-0.0 and 0.0 tie as lexsort's)
    start = rng.integers(0, 4, size=n).astype(np.int64)
    end = start + rng.integers(0, 3, size=n)
    motion = rng.integers(0, 3, size=n).astype(np.int64)
    want = np.lexsort((start, motion, start - end, neg))[:max(min(k, n), 0)]
    assert rank_rows(neg, start, end, motion, k).tolist() == want.tolist()


# -- huge pages -----------------------------------------------------------------------------

@pytest.mark.parametrize("n, dtype", [(10, np.int32), (chain.HUGE_MIN_BYTES // 4, np.int32),
                                      (chain.HUGE_MIN_BYTES + 3, np.int64)])
def test_huge_empty_is_an_empty_array(n, dtype):
    a = chain.huge_empty(n, dtype)
    assert a.shape == (n,) and a.dtype == dtype and a.flags.writeable and a.flags.c_contiguous
    a[:] = np.arange(n, dtype=dtype)
    assert a[-1] == n - 1 and int(a.sum()) == n * (n - 1) // 2


class _Refusing:
    """An mmap module whose anonymous maps or huge-page advice are refused."""

    MAP_PRIVATE, MAP_ANONYMOUS, MADV_HUGEPAGE = mmap.MAP_PRIVATE, mmap.MAP_ANONYMOUS, 14

    def __init__(self, where):
        self.where = where

    def mmap(self, *a, **k):
        if self.where == "map":
            raise OSError(12, "Cannot allocate memory")
        m = mmap.mmap(*a, **k)
        return _NoAdvice(m) if self.where == "advise" else m


class _NoAdvice:
    def __init__(self, m):
        self.m = m

    def madvise(self, *a):
        raise OSError(22, "Invalid argument")


@pytest.mark.parametrize("where", ["map", "advise"])
def test_huge_empty_falls_back_where_refused(monkeypatch, where):
    monkeypatch.setattr(chain, "mmap", _Refusing(where))
    n = chain.HUGE_MIN_BYTES // 4 + 5
    a = chain.huge_empty(n, np.int32)
    a[:] = 7
    assert a.shape == (n,) and a.dtype == np.int32 and int(a.sum()) == 7 * n


def test_huge_empty_without_madv_hugepage(monkeypatch):
    class NoAdvise:
        MAP_PRIVATE, MAP_ANONYMOUS = mmap.MAP_PRIVATE, mmap.MAP_ANONYMOUS
        mmap = staticmethod(mmap.mmap)

    monkeypatch.setattr(chain, "mmap", NoAdvise())
    a = chain.huge_empty(chain.HUGE_MIN_BYTES, np.int64)
    assert a.shape == (chain.HUGE_MIN_BYTES,) and a.dtype == np.int64


# -- chain_spec's one pass ------------------------------------------------------------------

def _fresh_spec(spec):
    """The same chain with every derived field worked out by its class's own properties."""
    pieces = tuple(chain.Piece(p.elements, p.gap_min, p.gap_path) for p in spec.pieces)
    return chain.ChainSpec(pieces, spec.before, spec.after, spec.size)


def _lists(x):
    if x is None:
        return None
    if isinstance(x, np.ndarray):
        return (x.dtype.str, x.tolist())
    return [_lists(y) for y in x]


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data(), tol=st.booleans(), tags=st.sampled_from(["", "", " $a", " @#1", "_* "]))
def test_chain_spec_one_pass_equals_the_properties(g_dbs, data, tol, tags):
    from index.query import compile_query

    pal = g_dbs[0][2]
    q = data.draw(tol_query(pal) if tol else gap_query(pal))
    if tags == "_* ":
        q = q.replace(": ", ": _{2,} ", 1)  # an open-end minimum
    else:
        q += tags
    atom = compile_query(q, G_ALPH).atoms[0]
    spec = atom.chain
    if spec is None:
        return
    ref = _fresh_spec(spec)
    assert _lists(spec.whole_runs) == _lists(ref.whole_runs), q
    assert _lists(spec.chain_kernel) == _lists(ref.chain_kernel), q
    for a, b in zip(spec.pieces, ref.pieces):
        assert a.run_factor == b.run_factor and _lists(a.run_bounds) == _lists(b.run_bounds), q
        assert a.lead_span == b.lead_span and a.plain == b.plain, q
        assert _lists(a.kernel) == _lists(b.kernel) and a.tol_eps.tolist() == b.tol_eps.tolist(), q


# -- bugs found (fixed ones kept as regressions) -----------------------------------------------------------------------------

def _one_key_index(motions: int, keyframes: int, symbols: int, seed: int, name: str):
    """An index of ``motions`` motions of ``keyframes`` keyframes each of one key ``w`` whose
    symbols (0..``symbols`` - 1) are drawn uniformly (seeded)."""
    rng = np.random.default_rng(seed)
    alph = {"w": Alphabet(0.0, float(symbols - 1), 1.0)}
    db = []
    for m in range(motions):
        frames = np.arange(keyframes, dtype=np.int64) * 2
        seq = KeySequence("w", frames, frames / 30.0, rng.integers(0, symbols, size=keyframes).astype(np.int16))
        db.append(MotionKeys(f"{name}{m}", 2 * keyframes / 30.0, 30.0, {"w": seq}, f"{name}/{m}"))
    return _open(db, alph)


@pytest.fixture(scope="module")
def many_symbols():
    """40 motions of 200 keyframes drawn from 3,000 symbols (~8,000 runs: past
    ``chain.ANCHOR_MIN_RUNS``, so a one-piece chain of sets starts from its deep anchors)."""
    ix = _one_key_index(40, 200, 3000, 0, "w")
    yield ix
    ix.close()


def test_deep_automaton_of_wide_sets_ends_within_its_budget(many_symbols):
    """Review 7's bug 1, fixed in e4d1e7a: deep._automaton/_moves cost E * (sum of the sets'
    sizes) * E before any deadline check (62 ranges of 3,000 symbols: ~1.4 s)."""
    q = "w: " + " ".join(["0..2999+"] * 62)
    many_symbols.clear_caches()
    t = time.perf_counter()
    try:
        many_symbols.search(q, limit=5, time_budget_s=0.1)
    except QueryTimeout:
        pass
    assert time.perf_counter() - t < 0.5


@pytest.fixture(scope="module")
def huge_alphabet():
    """10 motions of 50 keyframes of a 30,000-symbol key."""
    ix = _one_key_index(10, 50, 30000, 1, "h")
    yield ix
    ix.close()


@pytest.mark.parametrize("q", [
    "w: " + " ".join(f"{i}..29999" for i in range(120)),  # ranges, each made symbol by symbol
    "w: [" + " ".join(["0..29999"] * 60) + "]+",  # one set of many ranges
    "w: " + " ".join(["_"] * 60),  # every _ is the whole alphabet
])
def test_wide_value_sets_are_refused_before_they_are_built(huge_alphabet, q):
    """Was a bug (pre-existing, kept by chain_spec's one pass): a query's wide ranges were made
    element by element, symbol by symbol, before any deadline check (validate.symbol_set's
    frozensets, chain_spec's per-symbol loop): 382 ranges of a 30,000-symbol key in 4 KB of
    text took ~1.6 s and ~1.1 GB under a 0.2 s budget. Now the symbols a query's sets name
    are counted as they are made (``validate.MAX_SET_SYMBOLS``) and a query past it is refused."""
    from index.query import QueryLimitError
    from index.query.validate import MAX_SET_SYMBOLS

    t = time.perf_counter()
    with pytest.raises(QueryLimitError, match=f"the limit is {MAX_SET_SYMBOLS}"):
        huge_alphabet.search(q, limit=5, time_budget_s=0.05)
    assert time.perf_counter() - t < 0.25


def test_value_sets_below_the_limit_still_run(huge_alphabet):
    """Twenty whole-alphabet ranges (600,000 symbols) are under the limit and answered: any
    20 keyframes, leftmost and not overlapping, so two matches in each motion of 50."""
    page = huge_alphabet.search("w: " + " ".join(["0..29999"] * 20), limit=5, time_budget_s=10)
    assert page.total == 20 and [(r.start_keyframe, r.end_keyframe) for r in page.results[:2]] == [(0, 19), (20, 39)]


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data(), which=st.integers(0, 1))
def test_deep_ranges_from_the_gram_tables_equal_the_searches(g_dbs, data, which):
    """The descent's first levels read from the two- to five-run tables (``deep._tables``,
    alphabets up to 64 / 16 / 16 / 10 symbols) find the same anchors as searching them."""
    from index.query import compile_query

    ix, _, pal = g_dbs[which]
    q = data.draw(tol_query(pal))
    atom = compile_query(q, G_ALPH).atoms[0]
    if atom.chain is None:
        return
    sx = ix.files.keys[atom.key].suffix
    da = deep.DeepAnchors(sx)
    args = (da._text, da._sa, da._counts, atom.chain.pieces[0], 0)
    got, ref = deep.deep_ranges(*args, grams=da._grams), deep.deep_ranges(*args, grams=None)
    assert (got is None) == (ref is None), q
    if got is not None:
        assert got[0].tolist() == ref[0].tolist() and got[1].tolist() == ref[1].tolist(), q


def _spec_fields(spec):
    return (spec.before, spec.after, spec.size, _lists(spec.whole_runs), _lists(spec.chain_kernel),
            [(p.gap_min, p.gap_path, p.plain, p.run_factor, _lists(p.run_bounds), p.lead_span, _lists(p.kernel),
              p.tol_eps.tolist(), [(e.symbols, e.min, e.max, e.path, e.tol, e.label, e.at, e.lut.tolist())
                                   for e in p.elements]) for p in spec.pieces])


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data(), gaps=st.sampled_from([None, " _* _+ ", " _{2,} _{0,} _* ", " _{3,} ", " _* _ "]))
def test_chain_spec_untagged_reading_equals_the_general_one(g_dbs, data, gaps):
    """``chain._split_untagged`` (6395dc2: a core of untagged repetitions and unbounded gaps
    read in one pass) builds the chain the general reading (``split_at_gaps``, ``_shape``)
    builds: every element, path, gap minimum and gap path."""
    from index.query import compile_query

    q = data.draw(gap_query(g_dbs[0][2]))
    if gaps is not None:
        q = q.replace(" _* ", gaps)
    atom = compile_query(q, G_ALPH).atoms[0]
    items = atom._top_items() if callable(getattr(atom, "_top_items", None)) else None
    got = atom.chain
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(chain, "_split_untagged", lambda items: None)
        ref = compile_query(q, G_ALPH).atoms[0].chain
    assert (got is None) == (ref is None), q
    if got is not None:
        assert _spec_fields(got) == _spec_fields(ref), (q, items)


def test_a_closed_index_says_so():
    """Was (before this session too): every query on a closed Index raised AttributeError
    from deep inside the engine. Now one clear error, on every entry point, the fused search's
    included (its atom named)."""
    from keys.errors import MotionkeysError

    db = _prepared_db(3, 12)
    ix = _open(db, P_ALPH)
    key = next(iter(P_ALPH))
    text = f"{key}: " + ("1+" if P_ALPH[key].names is None else f"{P_ALPH[key].names[0]}+")
    assert ix.motion_best(text).total == Oracle(db, P_ALPH).motion_best(text).total  # (open: answered)
    ix.close()
    for call in (lambda: ix.search(text), lambda: ix.search_json(text), lambda: ix.motion_best(text),
                 lambda: ix.search({"atom": {"key": key, "pattern": "_"}})):
        with pytest.raises(MotionkeysError, match="the index is closed"):
            call()
    with pytest.raises(AtomError, match="the index is closed"):
        fuse_search(ix, [text])

"""Semantics of every pattern construct on hand-made sequences, validation against
alphabets, limits, and the necessary-factor property the index relies on."""
from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from keys.alphabet import Alphabet

from index.query import ast, compile_query
from index.query.errors import QueryLimitError, QueryTimeout, QueryValueError, UnknownKeyError
from index.query.validate import symbol_set

SUPPORT = Alphabet.categorical(["FL", "LF", "RF", "BF", "LH", "RH", "BH"])
NUM = Alphabet(0.0, 10.0, 1.0)
ALPHABETS = {"support": SUPPORT, "disp.right_hand": NUM, "disp.left_hand": NUM, "com_disp": NUM}


def sup(text: str) -> np.ndarray:
    return np.array([SUPPORT.names.index(w) for w in text.split()], dtype=np.int16)


def spans(query: str, symbols, times=None) -> list[tuple[int, int]]:
    atom = compile_query(query, ALPHABETS).atoms[0]
    symbols = np.asarray(symbols, dtype=np.int16)
    times = np.arange(len(symbols)) * 0.1 if times is None else times
    return [(m.start, m.end) for m in atom.find(symbols, times)]


S = "BF BF RF RF BH LF LF RF BF"  # 0..8

CASES = [
    # query, sequence (support words or numbers), expected (start, end) spans
    ("support: BF", S, [(0, 0), (1, 1), (8, 8)]),
    ("support: BF+", S, [(0, 1), (8, 8)]),  # a run is taken whole
    ("support: RF+", S, [(2, 3), (7, 7)]),
    ("support: BF RF", S, [(1, 2)]),
    ("support: BF+ RF+ BH+", S, [(0, 4)]),
    ("support: BF+ RF+ BH+ LF+ RF+ BF+", S, [(0, 8)]),
    ("support: (BF+ RF+ BH+ LF+ RF+ BF+) | (BF+ LF+ BH+ RF+ LF+ BF+)", "LF BF LF BH RF LF BF RF", [(1, 6)]),
    ("support: _", "BF RF", [(0, 0), (1, 1)]),
    ("support: BF _ RF", "BF LH RF BF RF", [(0, 2)]),
    ("support: RF _* BF", S, [(2, 8)]),  # gap as short as possible, from the leftmost RF
    ("support: BH _+ RF", "BH RF LF RF", [(0, 3)]),
    ("support: BH _+ RF", "BH RF", []),
    ("support: BF _{2} BH", S, [(1, 4)]),
    ("support: BF _{1,3} BH", S, [(0, 4)]),  # leftmost start wins over the shorter gap
    ("support: BF _{0,1} RF", S, [(0, 2)]),
    ("support: BF{2}", "BF BF BF BF BF", [(0, 1), (2, 3)]),
    ("support: BF{2,3}", "BF BF BF BF BF", [(0, 2), (3, 4)]),  # takes 3 while it can
    ("support: BF{2,}", "BF RF BF BF BF", [(2, 4)]),
    ("support: BF? RF", "BF RF LF RF", [(0, 1), (3, 3)]),
    ("support: BF* RF", "BF BF RF RF", [(0, 2), (3, 3)]),
    ("support: BF+ BF", "BF BF BF", []),  # the run never gives a keyframe back
    ("support: (BF RF)+", "BF RF BF RF LF BF RF", [(0, 3), (5, 6)]),
    ("support: (BF RF){2}", "BF RF BF RF BF RF", [(0, 3)]),
    ("support: BF | RF", "RF BF", [(0, 0), (1, 1)]),
    ("support: (BF | BF RF) LF", "BF RF LF", [(0, 2)]),  # options are tried in order
    ("support: [LF RF]", "BF LF RF BH", [(1, 1), (2, 2)]),
    ("support: [LF RF]+", "BF LF RF LF BH", [(1, 3)]),
    ("support: [^ BF]+", "BF LF RF BF", [(1, 2)]),
    ("disp.right_hand: 3..5", [1, 3, 4, 5, 6], [(1, 1), (2, 2), (3, 3)]),
    ("disp.right_hand: 3..5+", [1, 3, 4, 5, 6], [(1, 3)]),
    ("disp.right_hand: (7~1)", [5, 6, 7, 8, 9], [(1, 1), (2, 2), (3, 3)]),
    ("disp.right_hand: (7~1)+", [5, 6, 7, 8, 9, 7], [(1, 3), (5, 5)]),
    ("disp.right_hand: (0~2)+", [0, 1, 2, 3], [(0, 2)]),  # clipped at the alphabet's end
    ("disp.right_hand: [1 (5~1) 9]+", [1, 4, 6, 9, 3], [(0, 3)]),
    ("disp.right_hand: 2 3 4 5", [1, 2, 3, 4, 5, 2, 3, 4, 5], [(1, 4), (5, 8)]),
    # leading / trailing unbounded gaps are not part of the match
    ("disp.right_hand: _* 7 _*", [1, 7, 2, 7], [(1, 1), (3, 3)]),
    ("disp.right_hand: _+ 7", [7, 1, 7], [(2, 2)]),
    ("disp.right_hand: 7 _+", [7, 1, 7], [(0, 0)]),
    ("disp.right_hand: _{2,} 7", [7, 7, 7], [(2, 2)]),
    ("disp.right_hand: _{1} 7", [7, 7, 7], [(0, 1)]),  # a bounded gap is part of the match
    # the trailing gap's minimum is checked on the way the piece matched (rule 3 makes it
    # final): 0+ takes the run, leaving too few keyframes, and never falls back to 0
    ("disp.right_hand: (0+ | 0) _{2,}", [0, 0, 0], []),
    ("disp.right_hand: (0+ | 0) _{2,}", [0, 0, 0, 1, 1], [(0, 2)]),
    # ... and on where the last piece was placed (the first 0 1 1 1 after the 3)
    ("disp.right_hand: 3 _* (0 1 1 1 | 1) _{2,}", [3, 0, 1, 1, 1, 2], []),
    ("disp.right_hand: 3 _* (0 1 1 1 | 1) _{2,}", [3, 0, 1, 1, 1, 2, 2], [(0, 4)]),
    ("disp.right_hand: _+ 3 _* 1 _+", [3, 3, 0, 1, 1], [(1, 3)]),
    # temporal constraints (times 0.0, 0.1, ...)
    ("disp.right_hand: 2 3 4 5 @0.5s", [0, 2, 3, 4, 5, 2, 3, 4, 5], []),
    ("disp.right_hand: 2 3 4 5 @0.4s", [0, 2, 3, 4, 5, 2, 3, 4, 5], [(1, 4)]),
    ("disp.right_hand: 2 @0.5s 3", [0, 2, 3, 4, 2, 2, 3], [(5, 6)]),
    ("support: BF+ @0.05s", "BF BF RF BF", [(0, 1)]),  # the keyframe at 0.05 s is #0
    ("support: BF+ @#3", "BF BF RF BF", [(3, 3)]),
    ("support: [^BF]{2} @#3", "BF LF BH RF LF BF", [(2, 3)]),  # rejected at 1, resumed at 2
    ("support: BF+ $a RF @$a", "BF RF", []),  # same-atom label: RF never shares BF's keyframe
    ("support: (BF+ $a | RF) LF", "RF LF", [(0, 1)]),  # untaken element: constraint vacuous
]


@pytest.mark.parametrize("query,seq,want", CASES, ids=[c[0] + " / " + str(c[1]) for c in CASES])
def test_semantics(query, seq, want):
    symbols = sup(seq) if isinstance(seq, str) else np.array(seq, dtype=np.int16)
    assert spans(query, symbols) == want


def test_no_match_in_empty_sequence():
    assert spans("support: BF", np.zeros(0, dtype=np.int16), np.zeros(0)) == []


def test_time_constraint_uses_the_keyframe_times():
    times = np.array([0.0, 0.3, 1.1, 1.2, 2.0])
    # the keyframe at 1.15 s is #2 (the last one at or before it)
    assert spans("disp.right_hand: 7+ @1.15s", [1, 7, 7, 1, 7], times) == [(1, 2)]
    assert spans("disp.right_hand: 7 @1.15s", [1, 7, 7, 1, 7], times) == [(2, 2)]


def test_element_matches_and_scores():
    atom = compile_query("support: BF+ _* BH", ALPHABETS).atoms[0]
    (m,) = atom.find(sup("RF BF BF LF LF BH"), np.arange(6) * 0.1)
    assert (m.start, m.end) == (1, 5)
    assert m.elements == (("0", 1, 2), ("1", 3, 4), ("2", 5, 5))
    assert m.score == pytest.approx(1 - 0.5 * 2 / 5)  # two gap keyframes in five
    one = compile_query("support: BF+", ALPHABETS).atoms[0]
    assert [m.elements for m in one.find(sup("BF BF RF"), np.arange(3.0))] == [()]  # the atom is the element
    inner = compile_query("support: _* BF+ _*", ALPHABETS).atoms[0]
    assert [m.elements for m in inner.find(sup("RF BF"), np.arange(2.0))] == [(("1", 1, 1),)]
    alt = compile_query("support: (BF+ RF) | LF", ALPHABETS).atoms[0]
    assert [m.elements for m in alt.find(sup("BF RF LF"), np.arange(3.0))] == [(), ()]
    tol = compile_query("disp.right_hand: (7~2)+", ALPHABETS).atoms[0]
    (m,) = tol.find(np.array([7, 8, 9], dtype=np.int16), np.arange(3.0))
    assert m.score == pytest.approx(1 - 0.5 * (0 + 0.5 + 1.0) / 3)
    exact = compile_query("disp.right_hand: 7+", ALPHABETS).atoms[0]
    assert exact.find(np.array([7, 7], dtype=np.int16), np.arange(2.0))[0].score == 1.0


def test_approximate_matching():
    atom = compile_query("support: BF RF BH ~1", ALPHABETS).atoms[0]
    t = np.arange(10) * 0.1
    hits = {(m.start, m.end): m.edits for m in atom.find(sup("LF BF LH BH LF LF"), t)}
    assert hits == {(1, 3): 1}  # one substitution
    hits = {(m.start, m.end): m.edits for m in atom.find(sup("LF BF BH LF"), t)}
    assert hits == {(1, 2): 1}  # one deletion
    four = compile_query("support: BF RF BH LF ~1", ALPHABETS).atoms[0]
    hits = {(m.start, m.end): m.edits for m in four.find(sup("BF RF LH BH LF"), t)}
    assert hits == {(0, 4): 1}  # one insertion
    assert atom.find(sup("BF LH LH BH"), t) == []  # two edits needed
    exact = atom.find(sup("BF RF BH"), t)
    assert [(m.start, m.end, m.edits, m.score) for m in exact] == [(0, 2, 0, 1.0)]
    assert compile_query("support: BF RF BH ~1", ALPHABETS).atoms[0].factors == ()


# ---------------------------------------------------------------- validation

def test_unknown_key_suggests_nearest():
    with pytest.raises(UnknownKeyError) as ei:
        compile_query("disp.rigth_hand: 3", ALPHABETS)
    assert "disp.right_hand" in ei.value.suggestions and "did you mean disp.right_hand" in str(ei.value)
    with pytest.raises(UnknownKeyError) as ei:
        compile_query("right_hand: 3", ALPHABETS)
    assert "disp.right_hand" in ei.value.suggestions


@pytest.mark.parametrize("query,fragment", [
    ("support: XF", "not one of FL LF RF BF LH RH BH"),
    ("support: bf", "did you mean BF"),
    ("support: 3", "categorical"),
    ("support: (3~1)", "categorical"),
    ("support: 1..2", "categorical"),
    ("disp.right_hand: BF", "numeric"),
    ("disp.right_hand: 11", "outside its alphabet (symbols 0..10)"),
    ("disp.right_hand: 2..12", "outside its alphabet"),
    ("disp.right_hand: (12~1)", "outside its alphabet"),
    ("support: BF*", "zero keyframes"),
    ("support: _*", "nothing but gaps"),
    ("support: _* _+", "nothing but gaps"),
    ("support: BF ~1", "would match anywhere"),
    ("support: BF @$a", "never defined"),
    ("support: BF $a AND support: RF $a", "defined twice"),
    ("support: (BF $a)+", "inside a repeated group"),
    ("support: BF AND NOT support: RF $a", "under NOT"),
    ("support: (BF RF)+ LF ~1", "repeated group"),
    ("support: BF WITHIN 9000s", "WITHIN"),
])
def test_values_refused(query, fragment):
    with pytest.raises(QueryValueError) as ei:
        compile_query(query, ALPHABETS)
    assert fragment in str(ei.value)


@pytest.mark.parametrize("query", [
    " AND ".join(f"support: BF{{{i}}}" for i in range(1, 20)),
    "support: BF{2000}",
    "support: " + " ".join(["BF"] * 500),
    "support: BF RF BH LF RF ~9",
    "support: " + " _* ".join(["BF"] * 20),
])
def test_limits(query):
    with pytest.raises(QueryLimitError):
        compile_query(query, ALPHABETS)


def test_adversarial_patterns_stay_fast():
    """Nested repetition and many gaps must not backtrack exponentially."""
    rng = np.random.default_rng(7)
    seq = rng.integers(0, 3, 20_000).astype(np.int16)
    t = np.arange(len(seq)) * 0.1
    for q in ["support: ((FL | FL LF)+)+ BH", "support: (_ | _ _)+ BH", "support: FL _* LF _* RF _* BH",
              "support: ([FL LF]+ _?)+ BH", "support: (FL* LF*)+ BH"]:
        atom = compile_query(q, ALPHABETS).atoms[0]
        t0 = time.perf_counter()
        assert atom.find(seq, t) == []
        assert time.perf_counter() - t0 < 5.0, q


def test_deadline_is_enforced():
    seq = np.tile(np.array([0, 1], dtype=np.int16), 20_000)
    atom = compile_query("support: FL* LF* FL* LF* BH RH ~1", ALPHABETS).atoms[0]
    with pytest.raises(QueryTimeout):
        atom.find(seq, np.arange(len(seq)) * 0.1, deadline=time.monotonic() + 0.2)


def test_regex_texts_are_exposed():
    atom = compile_query("support: BF+ _* RF", ALPHABETS).atoms[0]
    assert atom.regex_text.startswith("(?s)")
    import re2  # the benchmark baseline must compile in google-re2

    assert re2.compile(atom.re2_text) is not None


# ---------------------------------------------------------------- factors

def test_factors_examples():
    f = compile_query("support: BF+ RF+ BH+", ALPHABETS).atoms[0].factors
    BF, RF, BH = ({SUPPORT.names.index(x)} for x in ("BF", "RF", "BH"))
    assert set(f) == {(frozenset(BF), frozenset(RF)), (frozenset(RF), frozenset(BH))}
    assert compile_query("disp.right_hand: (7~1)", ALPHABETS).atoms[0].factors == ((frozenset({6, 7, 8}),),)
    assert compile_query("support: BF | _", ALPHABETS).atoms[0].factors == ()
    assert compile_query("disp.right_hand: 1 2 3", ALPHABETS).atoms[0].factors == (
        (frozenset({1}), frozenset({2}), frozenset({3})),)
    cart = compile_query("support: (BF+ RF+ BH+ LF+ RF+ BF+) | (BF+ LF+ BH+ RF+ LF+ BF+)", ALPHABETS).atoms[0]
    assert cart.factors and all(len(x) == 2 for x in cart.factors)


# random patterns over a 4-symbol numeric key, random sequences: every match contains
# every factor, inside the match
SMALL = {"k": Alphabet(0.0, 3.0, 1.0)}
_val = st.integers(0, 3).map(str)
_leaf = st.one_of(
    _val, st.just("_"),
    st.builds(lambda a, b: f"{min(a, b)}..{max(a, b)}", st.integers(0, 3), st.integers(0, 3)),
    st.builds(lambda c, e: f"({c}~{e})", st.integers(0, 3), st.integers(0, 1)),
    st.lists(_val, min_size=1, max_size=3).map(lambda xs: "[" + " ".join(xs) + "]"),
    st.lists(_val, min_size=1, max_size=2).map(lambda xs: "[^" + " ".join(xs) + "]"),
)
_quant = st.sampled_from(["", "", "+", "*", "?", "{2}", "{1,2}", "{0,2}", "{2,}"])
_pat = st.recursive(
    st.builds(lambda x, q: x + q, _leaf, _quant),
    lambda c: st.one_of(
        st.lists(c, min_size=2, max_size=4).map(" ".join),
        st.builds(lambda xs, q: "(" + " | ".join(xs) + ")" + q, st.lists(c, min_size=2, max_size=3), _quant),
        st.builds(lambda xs, q: "(" + " ".join(xs) + ")" + q, st.lists(c, min_size=2, max_size=3), _quant),
    ),
    max_leaves=7,
)


def _contains(symbols, start, end, factor) -> bool:
    n = len(factor)
    return any(all(int(symbols[i + j]) in factor[j] for j in range(n)) for i in range(start, end - n + 2))


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_pat, st.lists(st.integers(0, 3), min_size=0, max_size=40), st.integers(0, 1))
def test_every_match_contains_every_factor(pattern, seq, runs):
    try:
        atom = compile_query(f"k: {pattern}", SMALL).atoms[0]
    except QueryValueError:
        return  # patterns that match zero keyframes are refused
    symbols = np.array(seq, dtype=np.int16)
    if runs:  # runs make long repeats likely, as in real key sequences
        symbols = np.repeat(symbols, 3)
    matches = atom.find(symbols, np.arange(len(symbols)) * 0.1)
    for m in matches:
        for f in atom.factors:
            assert _contains(symbols, m.start, m.end, f), (pattern, symbols.tolist(), m, f)


def _holds_runs(vals: list, r: int, factor) -> bool:
    """The runs from ``r`` on hold ``factor`` as ``KeySuffixIndex.ranges`` reads it: each run
    takes one or more consecutive elements whose sets all hold its value."""
    def fits(r, j):
        if j == len(factor):
            return True
        if r >= len(vals):
            return False
        t = j
        while t < len(factor) and vals[r] in factor[t]:
            t += 1
            if fits(r + 1, t):
                return True
        return False
    return fits(r, 0)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_pat, st.lists(st.integers(0, 3), min_size=0, max_size=40), st.integers(0, 1))
def test_every_match_holds_every_run_factor(pattern, seq, runs):
    """``CompiledAtomic.run_factors`` (sets over runs, narrowed after possessive stretches)
    are necessary: the runs a match overlaps hold each of them."""
    try:
        atom = compile_query(f"k: {pattern}", SMALL).atoms[0]
    except QueryValueError:
        return
    symbols = np.array(seq, dtype=np.int16)
    if runs:
        symbols = np.repeat(symbols, 3)
    factors = atom.run_factors
    starts = [i for i in range(len(symbols)) if i == 0 or symbols[i] != symbols[i - 1]]
    vals = [int(symbols[i]) for i in starts]
    for m in atom.find(symbols, np.arange(len(symbols)) * 0.1):
        first = max(i for i, s in enumerate(starts) if s <= m.start)
        last = max(i for i, s in enumerate(starts) if s <= m.end)
        for f in factors:
            assert any(_holds_runs(vals[:last + 1], r, f) for r in range(first, last + 1)), (pattern, seq, m, f)


def test_run_factors_narrow_after_a_possessive_stretch():
    def rf(q):
        return [tuple(sorted(s) for s in f) for f in compile_query(q, SMALL).atoms[0].run_factors]

    assert rf("k: (1~1)+ (2~1)+") == [([0, 1, 2], [3])]  # after 0..2 the next run is 3
    assert rf("k: 1+ 2+ 3") == [([1], [2], [3])]
    assert rf("k: 1{1,2} [1 2]") == [([1], [1, 2])]  # bounded: the stretch may go on
    assert rf("k: [1 2]+ 1") == [([1, 2], [])]  # impossible: the factor occurs nowhere


# ~k takes values, runs, gaps, sequences and alternation (no repeated groups)
_fseq = st.lists(st.builds(lambda x, q: x + q, _leaf, _quant), min_size=1, max_size=5).map(" ".join)
_fpat = st.one_of(_fseq, st.lists(_fseq, min_size=2, max_size=3).map(lambda xs: "(" + ") | (".join(xs) + ")"))


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_fpat, st.lists(st.integers(0, 3), min_size=0, max_size=40), st.integers(1, 2), st.integers(0, 1))
def test_every_fuzzy_match_contains_a_factor_choice(pattern, seq, k, runs):
    try:
        atom = compile_query(f"k: {pattern} ~{k}", SMALL).atoms[0]
    except (QueryValueError, QueryLimitError):
        return
    symbols = np.array(seq, dtype=np.int16)
    if runs:
        symbols = np.repeat(symbols, 3)
    for m in atom.find(symbols, np.arange(len(symbols)) * 0.1):
        if atom.factor_choices:
            assert any(all(_contains(symbols, m.start, m.end, f) for f in choice) for choice in atom.factor_choices), (
                pattern, symbols.tolist(), m, atom.factor_choices)


_lead = st.sampled_from(["", "_* ", "_+ ", "_{2,} ", "_ _* "])
_trail = st.sampled_from(["", " _*", " _{2,}", " _+", " _* _"])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_pat, _lead, _trail, st.lists(st.integers(0, 3), min_size=0, max_size=40))
@example(pattern="(0+ | 0)", lead="", trail=" _{2,}", seq=[0, 0, 0])  # piece fell back to 0 for the gap
@example(pattern="3 _* (0 1 1 1 | 1)", lead="", trail=" _{2,}", seq=[3, 0, 1, 1, 1, 2])  # last piece moved on
def test_piecewise_matcher_equals_the_exposed_regex(pattern, lead, trail, seq):
    """``find`` (pieces with memoised searches) == a plain scan with ``regex_text``."""
    import regex

    try:
        atom = compile_query(f"k: {lead}{pattern}{trail}", SMALL).atoms[0]
    except QueryValueError:
        return
    symbols = np.array(seq, dtype=np.int16)
    text = "".join(map(chr, seq))
    rx, want, pos = regex.compile(atom.regex_text), [], 0
    while pos <= len(text):
        m = rx.search(text, pos)
        if m is None:
            break
        if m.end() == m.start():
            pos = m.start() + 1
            continue
        want.append((m.start(), m.end() - 1))
        pos = m.end()
    assert [(m.start, m.end) for m in atom.find(symbols, np.arange(len(seq)) * 0.1)] == want


# docs/query-language.md rules 1-5 transcribed as a plain backtracking matcher over a
# simplified tree (no regexes): ``find`` must agree with the documented semantics, not only
# with the regex the same code generates.
def _gap(p) -> bool:
    return isinstance(p, ast.Repeat) and isinstance(p.item, ast.Any)


def _open_gap(p) -> bool:
    return _gap(p) and p.max is None


def _ends(p, t, i):
    """End positions of ``p`` matched at ``i``, in the order the rules prefer them."""
    if isinstance(p, ast.Tagged):
        yield from _ends(p.item, t, i)
    elif isinstance(p, (ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any)):
        if i < len(t) and t[i] in symbol_set(p, SMALL["k"], "k"):
            yield i + 1
    elif isinstance(p, ast.Alt):  # rule 4: options in order
        for o in p.options:
            yield from _ends(o, t, i)
    elif _gap(p):  # rule 3: as short as possible
        yield from range(i + p.min, (len(t) if p.max is None else min(len(t), i + p.max)) + 1)
    elif isinstance(p, ast.Repeat):  # rule 2: possessive, the first full greedy way only
        e = next(_greedy(p, t, i, 0), None)
        if e is not None:
            yield e
    else:  # a Seq; rule 3 in a group: an open gap and what follows it are placed for good
        segs: list[list] = [[]]
        for it in p.items:
            if _open_gap(it):
                segs.append([])
            segs[-1].append(it)
        yield from _segments(segs, t, i)


def _greedy(p, t, i, count):
    if p.max is None or count < p.max:
        for e in _ends(p.item, t, i):
            if e == i and count >= p.min:
                yield i  # an empty repetition ends the run (as regex engines do)
                continue
            yield from _greedy(p, t, e, count + 1)
    if count >= p.min:
        yield i


def _items(items, t, i):
    if not items:
        yield i
        return
    for e in _ends(items[0], t, i):
        yield from _items(items[1:], t, e)


def _segments(segs, t, i):
    if len(segs) == 1:
        yield from _items(segs[0], t, i)
        return
    for e in _items(segs[0], t, i):
        f = next(_items(segs[1], t, e), None)
        if f is not None:
            yield from _segments([[]] + segs[2:], t, f)


def _documented_spans(pattern, t) -> list[tuple[int, int]]:
    items = list(pattern.items) if isinstance(pattern, ast.Seq) else [pattern]

    def end_gaps(seq):  # rule 5: open gaps at the ends are not part of the match
        n, mins = 0, 0
        for it in seq:
            if not (_gap(it) or isinstance(it, ast.Any)):
                break
            n, mins = n + 1, mins + (it.min if _gap(it) else 1)
        return (n, mins) if any(_open_gap(x) for x in seq[:n]) else (0, 0)

    nl, before = end_gaps(items)
    nr, after = end_gaps(items[nl:][::-1])
    pieces, gap_mins = [[]], [0]
    for it in items[nl:len(items) - nr]:  # rule 3: cut at the top-level open gaps
        if _open_gap(it):
            pieces.append([])
            gap_mins.append(it.min)
        else:
            pieces[-1].append(it)
    n, out, pos = len(t), [], 0
    while True:  # rule 1
        for s in range(max(pos, before), n + 1):
            e = next(_items(pieces[0], t, s), None)
            for piece, g in zip(pieces[1:], gap_mins[1:]):
                if e is None:
                    break
                e = next((x for q in range(e + g, n + 1) for x in [next(_items(piece, t, q), None)] if x is not None), None)
            if e is not None and e > s and n - e >= after:
                out.append((s, e - 1))
                pos = e
                break
        else:
            return out


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_pat, _lead, _trail, st.lists(st.integers(0, 3), min_size=0, max_size=16))
@example(pattern="(0+ | 0)", lead="", trail=" _{2,}", seq=[0, 0, 0])
@example(pattern="3 _* (0 1 1 1 | 1)", lead="", trail=" _{2,}", seq=[3, 0, 1, 1, 1, 2])
@example(pattern="3 _* (0 1 1 1 | 1)", lead="", trail=" _{2,}", seq=[3, 0, 1, 1, 1, 2, 2])
def test_matcher_follows_the_documented_rules(pattern, lead, trail, seq):
    try:
        atom = compile_query(f"k: {lead}{pattern}{trail}", SMALL).atoms[0]
    except QueryValueError:
        return
    got = [(m.start, m.end) for m in atom.find(np.array(seq, dtype=np.int16), np.arange(len(seq)) * 0.1)]
    assert got == _documented_spans(atom.atom.pattern, seq)


def test_documented_examples_compile():
    """Every query line in docs/query-language.md's code blocks compiles against the default
    registry's alphabets (the docs stay in step with the code)."""
    from pathlib import Path

    from keys.registry import default_registry

    alphabets = default_registry().alphabets()
    doc = (Path(__file__).resolve().parents[1] / "docs" / "query-language.md").read_text()
    blocks = doc.split("```")[1::2]
    blocks = [b for b in blocks if "Error" not in b]  # the error examples are meant to fail
    queries = [line.split("  #")[0].strip() for b in blocks for line in b.splitlines()
               if ": " in line and not line.lstrip().startswith(("#", "query ", "atom ", "Query", "Unknown"))
               and line.split(":")[0].strip() in alphabets]
    assert len(queries) >= 10
    for q in queries:
        compile_query(q, alphabets)


def test_large_alphabet_uses_wide_characters():
    big = {"k": Alphabet(0.0, 999.0, 1.0)}
    atom = compile_query("k: 300+ (700~2) [5 999]", big).atoms[0]
    seq = np.array([1, 300, 300, 701, 999, 300, 702, 5], dtype=np.int16)
    assert [(m.start, m.end) for m in atom.find(seq, np.arange(8.0))] == [(1, 4), (5, 7)]
    assert atom.factors  # sets stay in symbol space


_run_el = st.sampled_from(["0+", "1+", "2+", "3+", "[1]+", "(2~0)+", "1{2,}", "1", "_", "_*", "_+", "_{2,}", "[1 2]+",
                           "(1~1)+", "0+ $a", "2+ @#1"])


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(st.lists(_run_el, min_size=1, max_size=7).map(" ".join))
def test_runs_imply_factors_only_when_every_keyframe_factor_is_implied(pattern):
    """``CompiledAtomic.runs_imply_factors`` lets the engine skip an atom's keyframe factors:
    only right when the run factors imply every one of them."""
    from index.engine import _implied

    try:
        atom = compile_query(f"k: {pattern}", SMALL).atoms[0]
    except (QueryValueError, QueryLimitError):
        return
    if atom.runs_imply_factors:
        runs = list(atom.run_factors)
        assert all(_implied(f, runs) for f in atom.factors if len(f)), (pattern, atom.factors, runs)


def test_runs_imply_factors_examples():
    def imply(p):
        return compile_query(f"k: {p}", SMALL).atoms[0].runs_imply_factors

    assert imply("1+ 2+ 3+") and imply("_* 1+ 2+ _* 3+ 0+ _*") and imply("1+ $a 2+")
    assert not imply("1+") and not imply("1+ 2+ _* 3+") and not imply("1{2,} 2+") and not imply("1 2")
    assert not imply("[1 2]+ 3+") and not imply("1+ _ 2+")

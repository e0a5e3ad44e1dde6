"""The compile's short cuts give what the long ways give: the per-token reader of plain
queries (``parse._plain_query``) the parser's trees, ``compile._top_facts`` ``min_len`` and
chain.py's ``is_chain``, the atoms compiled from ``validate``'s facts the atoms compiled
without them, ``CompiledAtomic.run_factors``/``runs_imply_factors`` the reference walks (once index/engine.py's)
functions, ``simplify`` (which keeps unchanged nodes) the copying rewrite it replaced,
``necessary_factors``' short cuts the reference algebra, and ``regexgen.chain_piece_texts``
the Emitter's walk."""
from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.query import ast, compile_query, factors, parse
from index.query.chain import is_chain
from index.query.compile import CompiledAtomic, _top_facts
from index.query.errors import QueryError
from index.query.parse import _Parser, _plain_query, parse_simplified
from index.query.regexgen import Emitter, chain_piece_texts, min_len, split_at_gaps
from index.query.simplify import simplify
from index.query.validate import symbol_set, validate
from tests.test_query_match import SMALL, _pat

# ---------------------------------------------------------------- plain queries

_KEYS = ["k", "support", "disp.left_hand"]
_BAD_KEYS = ["AND", "WITHIN", "_k", "k2 k"]
_ELS = ["4", "12", "BF", "RF", "a.b", "x-1", "ANDY", "(3~1)", "( 3 ~ 1 )", "_"]
_BAD_ELS = ["[4]", "4..5", "4.5", "4a", "(3~1", "AND", "OR", "NOT", "(", ")", "|", "~1", ":", "::", "_a", "-1"]
_QUANTS = ["", "", "+", "+", "*", "?"]
_BAD_QUANTS = ["++", "{2}", " +", "+?"]
_TAGS = ["", "", "", " $t", " @$t", " @$u", " @#3", " @0.5s", " @250ms", "  $t @$u"]
_BAD_TAGS = [" @3", " @#3.5", " $AND", " $t $u", " @$t $t", " # c", " $", " @", "$t", " $ t", " @#3s"]
_SEPS = [" ", " ", "  ", "\t", "\n"]
_BAD_SEPS = ["", ":"]
_JOINS = [" AND ", " AND ", "\nAND\t", " OR "]
_BAD_JOINS = [" ", " AND", "AND ", " AND NOT ", " WITHIN 1s AND ", " OR NOT "]
_WRAPS = [("", ""), ("", ""), ("(", ")"), ("( ", " )")]
_BAD_WRAPS = [("(", ""), ("", ")"), ("((", "))"), ("(", ") x")]
_TAILS = ["", "", " WITHIN 10s", " WITHIN 500ms", " WITHIN 0.5s "]
_BAD_TAILS = [" WITHIN 1", " WITHIN 1s 2", " WITHIN", " ~1", " WITHIN 1s WITHIN 2s", " AND"]


def _mostly(good: list, bad: list):
    """Mostly one of ``good``, else a near miss from ``bad``."""
    return st.sampled_from(good * (3 * len(bad) // len(good) + 3) + bad)


@st.composite
def _soup(draw) -> str:
    """Query-like text: mostly plain queries, with near misses in every position."""
    atoms = []
    for _ in range(draw(st.integers(1, 3))):
        key = draw(_mostly(_KEYS, _BAD_KEYS)) + draw(_mostly([":", " : "], ["::", ""]))
        els = draw(st.lists(st.tuples(_mostly(_ELS, _BAD_ELS), _mostly(_QUANTS, _BAD_QUANTS), _mostly(_TAGS, _BAD_TAGS),
                                      _mostly(_SEPS, _BAD_SEPS)), min_size=1, max_size=4))
        left, right = draw(_mostly(_WRAPS, _BAD_WRAPS))
        atoms.append(left + key + " " + "".join(e + q + t + s for e, q, t, s in els) + right)
    text = atoms[0]
    for a in atoms[1:]:
        text += draw(_mostly(_JOINS, _BAD_JOINS)) + a
    return draw(st.sampled_from(["", " ", "\n"])) + text + draw(_mostly(_TAILS, _BAD_TAILS))


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_soup())
def test_plain_query_is_the_parsers_tree(text):
    """The per-token reader returns the parser's tree or None; where the parser refuses the
    text it always returns None, so ``parse`` raises the parser's error."""
    try:
        want = _Parser(text).query()
    except QueryError as exc:
        assert _plain_query(text) is None, text
        with pytest.raises(type(exc)) as err:
            parse(text)
        assert str(err.value) == str(exc)
        return
    fast = _plain_query(text)
    assert fast is None or fast == want, text
    assert parse(text) == want and parse_simplified(text) == simplify(want)


_GOOD_ELS = ["4", "12", "BF", "a.b", "x-1", "(3~1)", "( 3 ~ 1 )", "_"]


@st.composite
def _plain(draw) -> str:
    atoms = []
    for _ in range(draw(st.integers(1, 4))):
        els = draw(st.lists(st.tuples(st.sampled_from(_GOOD_ELS), st.sampled_from(["", "+", "*", "?"]),
                                      st.sampled_from(["", " $t", " @$t", " @#3", " @0.5s", " $a @$b", " @1s @$c"]),
                                      st.sampled_from([" ", "  ", "\t"])), min_size=1, max_size=6))
        atom = draw(st.sampled_from(_KEYS[:3])) + ": " + "".join(e + q + t + s for e, q, t, s in els)
        atoms.append("(" + atom + ")" if draw(st.booleans()) else atom)
    within = draw(st.sampled_from(["", " WITHIN 2s", " WITHIN 300ms", " WITHIN 0.25s"]))
    return draw(st.sampled_from([" AND ", " OR "])).join(atoms) + within


@settings(max_examples=400, deadline=None)
@given(_plain())
def test_plain_queries_take_the_per_token_reader(text):
    fast = _plain_query(text)
    assert fast is not None, text
    assert fast == _Parser(text).query(), text
    assert simplify(fast) == fast and parse_simplified(text) == fast  # simplified as read


def test_plain_query_examples():
    for text in ("support: BF+ RF+ BH", "disp.left_hand: (1~1)+ (4 ~ 1)+ 3 4+", " k :  4+  5 ", "k: ANDY+",
                 "k: 4 AND j: 5", "k: _* 4", "k: 4+ $t 5 AND j: 6 @$t WITHIN 2s", "k: 4 @#3 @0.5s 5? 6*",
                 "(k: 4+ 5+) OR (j: (2~1)+)", "(k: 4) AND j: 5 WITHIN 1s"):
        assert _plain_query(text) is not None, text
    for text in ("k: 4a", "k: AND", "k: 4 OR j: 5 AND l: 6", "k: 4.5", "k: BF++", "k::4", "AND: 4", "k: 4 # c", "k: 4 ~1",
                 "k: 4 $a $b", "k: 4 AND $t j: 5", "k: 4 WITHIN 1s AND j: 5", "k: [4]", "k: 4+$t", "((k: 4))",
                 "(k: 4 AND j: 5)", "(k: 4", "k: 4)", "(k: 4) j: 5", "k: (4 5)+"):
        assert _plain_query(text) is None, text


# ---------------------------------------------------------------- compiled atoms

_RUNNY = st.lists(st.sampled_from(["0+", "1+", "2+", "3+", "[1]+", "[1 2]+", "(2~0)+", "(1~1)+", "1{2,}", "1{2,3}",
                                   "1", "[^1]", "_", "_*", "_+", "_{2,}", "_{1,2}", "0+ $a", "2+ @#1", "1 @$a",
                                   "(1 2)+", "(1 | 2)", "1?", "1*", "_* $b"]),
                  min_size=1, max_size=7).map(" ".join)
_PATTERNS = st.one_of(_pat, _RUNNY)


def _compiled(pattern: str):
    try:
        return compile_query(f"k: {pattern}", SMALL).atoms[0]
    except QueryError:
        return None


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_PATTERNS)
def test_top_facts_are_min_len_and_is_chain(pattern):
    atom = _compiled(pattern)
    if atom is None:
        return
    items = atom._split_args[0] if not atom.edits else None
    if items is not None:
        assert _top_facts(items) == (sum(min_len(it) for _, it in items), is_chain(items)), pattern
        assert atom.is_chain == is_chain(items)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_PATTERNS, st.sampled_from(["", " ~1"]))
def test_atoms_compiled_from_validates_facts_are_the_atoms_compiled_alone(pattern, edits):
    """``compile_query`` hands each atom ``validate``'s symbol sets and labels; an atom that
    resolves its own (``CompiledAtomic`` without them) is the same in every field read."""
    try:
        q = compile_query(f"k: {pattern}{edits}", SMALL)
    except QueryError:
        return
    fast = q.atoms[0]
    tree = q.tree
    alone = CompiledAtomic(ast.atoms(tree)[0], SMALL["k"], 0, frozenset(_labels(ast.atoms(tree)[0].pattern)))
    assert fast._local_labels == alone._local_labels
    assert fast._sets == alone._sets
    for node_id, s in fast._sets.items():
        assert isinstance(s, frozenset)
    assert (fast.open_left, fast.open_right, fast._after) == (alone.open_left, alone.open_right, alone._after)
    assert fast.factors == alone.factors and fast.factor_choices == alone.factor_choices
    assert fast.regex_text == alone.regex_text and fast.re2_text == alone.re2_text
    assert fast.is_chain == alone.is_chain and fast.run_factors == alone.run_factors


def _labels(p) -> set:
    out = set()
    if isinstance(p, ast.Tagged) and p.label is not None:
        out.add(p.label)
    for c in ast.children(p):
        out |= _labels(c)
    return out


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_PATTERNS)
def test_validate_resolves_every_single_keyframe_node(pattern):
    try:
        tree = simplify(parse(f"k: {pattern}"))
        facts: list = []
        validate(tree, SMALL, facts)
    except QueryError:
        return
    want = {}
    stack = [tree.expr.pattern]
    while stack:
        p = stack.pop()
        if isinstance(p, (ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any)):
            want[id(p)] = symbol_set(p, SMALL["k"], "k")
        stack.extend(ast.children(p))
    assert facts[0].sets == want
    assert facts[0].labels == frozenset(_labels(tree.expr.pattern))


def _reference_run_factors(atom) -> list[tuple[frozenset[int], ...]]:
    """Necessary factors of an atom *over runs*, which the run-level suffix index can use
    and keyframe-level factors cannot express, by the long way (a walk of the atom's tree):
    the reference ``CompiledAtomic.run_factors``, worked out in the compile's own walk, is
    held to (it was the engine's until the compile took it over).

    ``BF+ RF+ LF+`` needs the runs BF, RF, LF one after the other; as keyframes it only
    implies ``BF RF`` and ``RF LF`` (the RF run may be long). In a maximal chunk of the
    pattern made of single keyframes and repetitions of one value, each element lies inside
    one run and consecutive elements in the same or the next run, which is exactly what
    ``KeySuffixIndex.ranges`` walks. Anything else (gaps, optional parts, alternation, a
    repeated set of several values) ends a chunk. Chunks of one element filter little and
    are left out. Approximate atoms (``~k``) have none.

    After an unbounded repetition of a set S (possessive, docs/query-language.md rule 2) the
    next element starts in a run whose value is outside S, so its set loses S there:
    ``(3~1)+ (4~1)+`` needs the runs ``{2 3 4} {5}`` one after the other, not ``{2 3 4} {3 4 5}``
    (a tolerance query's factors hit a fraction of the motions they did).
    """
    from index.query import ast
    from index.query.validate import symbol_set

    if getattr(atom, "edits", 0):
        return []
    single = (ast.Value, ast.Range, ast.Tolerance, ast.Set)
    BREAK = None

    def unwrap(p):
        while isinstance(p, ast.Tagged):
            p = p.item
        return p

    known = getattr(atom, "_sets", {})  # the compiled atom's sets of its leaves, by id

    def sset(p):
        found = known.get(id(p))
        return found if found is not None else symbol_set(p, atom.alphabet, atom.key)

    def walk(p) -> list:  # (set, tail) per element, BREAK between chunks
        p = unwrap(p)
        if isinstance(p, single):
            return [(sset(p), False)]
        if isinstance(p, ast.Seq):
            return [x for it in p.items for x in walk(it)]
        if isinstance(p, ast.Repeat) and p.min >= 1:
            item = unwrap(p.item)
            if isinstance(item, single):
                s = sset(item)
                # one value: the whole stretch is inside one run; several: the stretch may
                # span runs, so only its first and last run join their neighbours. tail: an
                # unbounded repetition is possessive (rule 2), so the run after its stretch
                # holds a value outside its set
                tail = p.max is None
                return [(s, tail)] if len(s) == 1 else [(s, False), BREAK, (s, tail)]
            inner = walk(item)
            return inner + [BREAK] + inner
        return [BREAK]

    chunks, cur = [], []
    after = None  # the set of the possessive stretch just before, if any
    for x in walk(atom.atom.pattern) + [BREAK]:
        if x is BREAK:
            if len(cur) >= 2:
                chunks.append(tuple(cur))
            cur, after = [], None
        else:
            s, tail = x
            # the next element starts in the run after a possessive stretch: outside its set
            # (an empty set then: the atom cannot match, and the factor occurs nowhere)
            cur.append(s - after if after is not None else s)
            after = s if tail else None
    return chunks


# The tokens of the patterns below, classified by hand (independently of the compiler's walk
# over the tree): a run of one value, ``V+`` (its value), an unbounded gap, or anything else.
_RUN_OF = {"0+": 0, "1+": 1, "2+": 2, "3+": 3, "[1]+": 1, "(2~0)+": 2, "0+ $a": 0, "2+ @#1": 2}
_GAPS = {"_*", "_+", "_{2,}", "_* $b"}
_NEITHER = ["1{2,}", "1{2,3}", "1", "[^1]", "_", "_{1,2}", "1 @$a", "(1 2)+", "(1 | 2)", "1?", "1*",
            "[1 2]+", "(1~1)+"]


def _reference_runs_imply_factors(tokens: list[str], edits: str) -> bool:
    """The rule ``CompiledAtomic.runs_imply_factors`` implements, read off the pattern's tokens:
    no edits, and every token a run of one value or an unbounded gap, the gaps cutting the
    runs into pieces of zero or at least two runs, consecutive runs of a piece of different
    values (``BF+ RF+ BF+ _* LF+ BF+``). Every keyframe factor is then one value or two
    consecutive ones of a piece, and the piece is a run factor (tests/test_query_match.py
    checks that implication on random patterns)."""
    if edits.strip():
        return False
    pieces: list[list[int]] = [[]]
    for t in tokens:
        if t in _GAPS:
            pieces.append([])
        elif t in _RUN_OF:
            pieces[-1].append(_RUN_OF[t])
        else:
            return False
    return all(len(p) != 1 and all(a != b for a, b in zip(p, p[1:])) for p in pieces)


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(sorted(_RUN_OF) + sorted(_GAPS) + _NEITHER), min_size=1, max_size=7),
       st.sampled_from(["", "", " ~1"]))
def test_runs_imply_factors_is_the_token_rule(tokens, edits):
    atom = _compiled(" ".join(tokens) + edits)
    if atom is None:
        return
    assert atom.runs_imply_factors == _reference_runs_imply_factors(tokens, edits), (tokens, edits)


def test_runs_imply_factors_token_rule_examples():
    assert _reference_runs_imply_factors(["1+", "2+", "_*", "3+", "0+"], "")
    assert _reference_runs_imply_factors(["_*", "0+ $a", "2+ @#1", "_+"], "")
    assert not _reference_runs_imply_factors(["1+", "2+"], " ~1")
    assert not _reference_runs_imply_factors(["1+", "[1]+"], "")  # the same value twice
    assert not _reference_runs_imply_factors(["1+", "2+", "_*", "3+"], "")  # a piece of one run
    assert not _reference_runs_imply_factors(["1+", "1*"], "")


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(_PATTERNS, st.sampled_from(["", "", " ~1"]))
def test_run_factors_are_the_reference_walks(pattern, edits):
    atom = _compiled(pattern + edits)
    if atom is None:
        return
    assert atom.run_factors == tuple(_reference_run_factors(atom)), pattern


def test_run_factors_examples():
    def runs(p):
        return [[sorted(s) for s in f] for f in compile_query(f"k: {p}", SMALL).atoms[0].run_factors]

    assert runs("1+ 2+ 3+") == [[[1], [2], [3]]]
    assert runs("(2~1)+ (3~0)+ _* 1 2") == [[[1, 2, 3], []], [[1], [2]]]
    assert runs("1 2 ~1") == [] and runs("1") == []
    atom = compile_query("k: 1+ 2+ _* 3+ 0+", SMALL).atoms[0]
    assert atom.runs_imply_factors and not compile_query("k: 1 2", SMALL).atoms[0].runs_imply_factors


# ---------------------------------------------------------------- simplify


def _simplify_copying(p):
    """The rewrite ``simplify._pattern`` was before it kept unchanged nodes (the oracle)."""
    if isinstance(p, ast.Seq):
        items: list = []
        for it in p.items:
            it = _simplify_copying(it)
            items.extend(it.items if isinstance(it, ast.Seq) else (it,))
        return items[0] if len(items) == 1 else ast.Seq(tuple(items))
    if isinstance(p, ast.Alt):
        opts: list = []
        for o in p.options:
            o = _simplify_copying(o)
            for x in o.options if isinstance(o, ast.Alt) else (o,):
                if x not in opts:
                    opts.append(x)
        return opts[0] if len(opts) == 1 else ast.Alt(tuple(opts))
    if isinstance(p, ast.Repeat):
        item = _simplify_copying(p.item)
        return item if p.min == 1 and p.max == 1 else ast.Repeat(item, p.min, p.max)
    if isinstance(p, ast.Tagged):
        return ast.Tagged(_simplify_copying(p.item), p.label, p.at)
    if isinstance(p, ast.Set) and not p.negated and len(p.items) == 1 and isinstance(p.items[0], ast.Value):
        return p.items[0]
    return p


_NESTY = st.recursive(
    st.sampled_from([ast.Value(1), ast.Value("BF"), ast.Any(), ast.Set((ast.Value(2),)), ast.Set((ast.Value(2),), True),
                     ast.Range(1, 2), ast.Tolerance(2, 1)]),
    lambda c: st.one_of(
        st.lists(c, min_size=1, max_size=3).map(lambda xs: ast.Seq(tuple(xs))),
        st.lists(c, min_size=1, max_size=3).map(lambda xs: ast.Alt(tuple(xs))),
        st.tuples(c, st.sampled_from([(1, 1), (1, None), (0, 1), (2, 3)])).map(lambda t: ast.Repeat(t[0], *t[1])),
        c.map(lambda x: ast.Tagged(x, "a")),
    ),
    max_leaves=8,
)


@settings(max_examples=500, deadline=None)
@given(_NESTY)
def test_simplify_is_the_copying_rewrite(p):
    got = simplify(p)
    assert got == _simplify_copying(p)
    assert simplify(got) is got  # a simplified tree is kept as it is


# ---------------------------------------------------------------- necessary factors


def _ranked_reference(fs: list, size: int) -> list:
    """``factors._ranked`` before it memoised its cuts and logs (the oracle)."""
    seen, out = set(), []
    for f in fs:
        for g in factors._split_full(tuple(f), size):
            if g not in seen:
                seen.add(g)
                out.append(g)
    out.sort(key=lambda g: (sum(math.log(max(len(s), 1) / size) for s in g), -len(g)))
    return out


def _necessary_factors_reference(core, sets: dict, size: int) -> tuple:
    i = factors.info(core, sets, size)
    ranked = _ranked_reference([*i.factors, i.prefix, i.suffix] + ([i.fixed] if i.fixed else []), size)
    kept: list = []
    for f in ranked:
        if not any(any(all(k[o + j] <= f[j] for j in range(len(f))) for o in range(len(k) - len(f) + 1)) for k in kept):
            kept.append(f)
        if len(kept) == factors.MAX_FACTORS:
            break
    return tuple(kept)


_VALUES = st.lists(st.sampled_from(["0", "1", "2", "3", "[1 2]", "[0 1 2 3]", "[^1]", "(2~1)", "1..3", "_"]),
                   min_size=2, max_size=30).map(" ".join)
_RUNS = st.lists(st.sampled_from(["0+", "1+", "(2~1)+", "(1~0)+", "[1 2]+", "[0 1 2 3]+", "_+", "3{1,4}", "2{1,}",
                                  "1+ $a", "2+ @#3", "3{2,}", "1{1}", "1*", "[^0]+"]),
                 min_size=2, max_size=26).map(" ".join)


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(st.one_of(_PATTERNS, _VALUES, _RUNS), st.sampled_from(["", "", " ~1"]))
def test_necessary_factors_are_the_reference_algebras(pattern, edits):
    """The memoised ranking and the short cuts for single keyframes and for runs one after
    the other give the factors the plain algebra gives."""
    atom = _compiled(pattern + edits)
    if atom is None:
        return
    assert factors.necessary_factors(atom._core, atom._sets, atom._size) == \
        _necessary_factors_reference(atom._core, atom._sets, atom._size), pattern


# ---------------------------------------------------------------- regex text of chain pieces

_CHAINY = st.lists(st.sampled_from(["0", "1+", "2{2,3}", "(2~1)", "(1~1)+", "(3~0)+", "[1 2]+", "[^0 1 2 3]+", "[^0 1 2 3]",
                                    "1..2{1,}", "0+ $a", "(2~1)+ $b", "3 @#2", "[1 3] $c @$a", "(1~1) @0.5s", "1 2",
                                    "_", "_*", "1*", "(1 2)+"]),
                   min_size=1, max_size=6).map(" ".join)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(st.one_of(_CHAINY, _PATTERNS))
def test_chain_piece_texts_are_the_emitters(pattern):
    """A piece of chain elements gets the Emitter's regex texts and groups from one loop."""
    atom = _compiled(pattern)
    if atom is None or atom.edits:
        return
    chunks, _ = split_at_gaps(atom._split_args[0])
    for chunk in chunks:
        top = len(chunk) != 1
        got = chain_piece_texts(chunk, atom._sets, top)
        if got is None:
            continue
        em = Emitter(atom._sets)
        cap = "".join(em.emit(it, path, top, "regex") for path, it in chunk)
        bare = "".join(Emitter(atom._sets).emit(it, path, False, "regex", record=False) for path, it in chunk)
        assert got == (cap, bare, em.groups), pattern


def test_chain_piece_texts_take_the_chain_pieces():
    atom = compile_query("k: 1+ (2~1)+ $a [^0 1 2 3] _* 3 @#2", SMALL).atoms[0]
    chunks, _ = split_at_gaps(atom._split_args[0])
    assert all(chain_piece_texts(c, atom._sets, True) is not None for c in chunks)
    assert chain_piece_texts([("0", ast.Any())], atom._sets, False) is None

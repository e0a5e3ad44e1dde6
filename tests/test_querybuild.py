"""capture.querybuild: a performance's key sequences -> query text."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from capture.querybuild import (
    FALLBACK,
    QueryParams,
    Segment,
    active_span,
    build_query,
    choose_window,
    drop_jitter,
    segment_symbols,
    typical_window,
)
from keys.alphabet import Alphabet
from keys.errors import MotionkeysError
from keys.sequence import KeySequence
from test_keyselect import draw_key_stats, draw_run_symbols  # the same draws as key selection's tests

SUPPORT = Alphabet.categorical(["LF", "RF", "BF", "LH", "RH", "BH", "FL"])
NUMERIC = Alphabet(0.0, 9.0, 1.0)


def seqs(**symbols: list[int]) -> dict[str, KeySequence]:
    n = len(next(iter(symbols.values())))
    frames = np.arange(n) * 3
    return {k: KeySequence(k, frames, frames / 30.0, np.asarray(v)) for k, v in symbols.items()}


def test_segments_are_plain_runs_without_tolerance():
    got = segment_symbols(np.array([2, 2, 3, 3, 3, 2]), 0)
    assert [(g.low, g.high, g.start, g.end) for g in got] == [(2, 2, 0, 1), (3, 3, 2, 4), (2, 2, 5, 5)]


def test_tolerance_merges_jitter_within_band():
    # 3 4 3 4 jitters within a band of width 2 (tolerance 1); 7 starts a new band
    got = segment_symbols(np.array([3, 4, 3, 4, 5, 7, 7]), 1)
    assert got == [Segment(3, 5, 0, 4), Segment(7, 7, 5, 6)]
    assert got[0].centre == 4


@given(st.lists(st.integers(0, 9), min_size=1, max_size=60), st.integers(0, 3))
@settings(max_examples=200, deadline=None)
def test_segments_partition_and_respect_band(symbols, tol):
    s = np.array(symbols)
    got = segment_symbols(s, tol)
    assert got[0].start == 0 and got[-1].end == len(s) - 1
    for a, b in zip(got, got[1:]):
        assert b.start == a.end + 1
        # maximal: the next symbol would break the band of the previous segment
        nxt = s[b.start]
        assert max(a.high, nxt) - min(a.low, nxt) > 2 * tol
    for g in got:
        part = s[g.start:g.end + 1]
        assert part.min() == g.low and part.max() == g.high and g.high - g.low <= 2 * tol
        assert abs(part - g.centre).max() <= tol


def test_drop_jitter_merges_neighbours():
    segs = segment_symbols(np.array([1, 1, 1, 5, 1, 1, 1, 7, 7, 7]), 0)
    got = drop_jitter(segs, 2, 0)
    assert [(g.low, g.start, g.end) for g in got] == [(1, 0, 6), (7, 7, 9)]


def test_choose_window_picks_largest_sum():
    assert choose_window([1, 1, 5, 5, 1], 2) == (2, 4)
    assert choose_window([1, 2], 5) == (0, 2)


def test_active_span_trims_still_ends():
    still, move = [0] * 5, [1, 2, 3, 4, 5]
    s = seqs(a=still + move + still, b=still + move[::-1] + still, c=[0] * 15)
    assert active_span(s, 0.3) == (4, 10)


def test_build_query_runs_tolerance_and_edits():
    s = seqs(**{"disp.right_hand": [0, 0, 4, 4, 5, 8, 8, 8, 4, 4, 0, 0]})
    q = build_query(s, ["disp.right_hand"], {"disp.right_hand": NUMERIC},
                    params=QueryParams(tolerance=1, edits=0.5, stillness=0.0, max_segments=10))
    assert q == "disp.right_hand: (0~1)+ (4~1)+ (8~1)+ (4~1)+ (0~1)+ ~2"


def test_build_query_categorical_and_combination():
    s = seqs(support=[2, 2, 1, 1, 2, 0, 0, 2], level=[1, 1, 1, 3, 3, 3, 5, 5])
    al = {"support": SUPPORT, "level": NUMERIC}
    q = build_query(s, ["support", "level"], al, params=QueryParams(tolerance=0, stillness=0.0))
    assert q == "(support: BF+ RF+ BF+ LF+ BF+) OR (level: 1+ 3+ 5+)"
    q_and = build_query(s, ["support", "level"], al, params=QueryParams(tolerance=0, stillness=0.0, combine="and"))
    assert " AND " in q_and


def test_window_limits_long_performances():
    s = seqs(k=[0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    q = build_query(s, ["k"], {"k": NUMERIC}, params=QueryParams(tolerance=0, max_segments=3, stillness=0.0))
    assert q.count("+") == 3


def test_still_performance_is_a_clear_error():
    s = seqs(k=[3] * 10)
    with pytest.raises(MotionkeysError, match="does not vary"):
        build_query(s, ["k"], {"k": NUMERIC})


def test_unknown_key_is_a_clear_error():
    s = seqs(k=[3, 4, 5])
    with pytest.raises(MotionkeysError, match="nope"):
        build_query(s, ["nope"], {"k": NUMERIC})


def test_automatic_keys_when_none_given():
    rng = np.random.default_rng(3)
    s = seqs(flat=[2] * 20, busy=list(rng.integers(0, 10, 20)), mild=[1] * 10 + [6] * 10)
    q = build_query(s, None, {"flat": NUMERIC, "busy": NUMERIC, "mild": NUMERIC},
                    params=QueryParams(stillness=0.0))
    assert "busy:" in q and "flat:" not in q


def test_typical_window_prefers_the_recurring_cycle():
    # a one-off 9 at the start, then the cycle 1 5 3 repeated
    segs = segment_symbols(np.array([9, 1, 5, 3, 1, 5, 3, 1, 5, 3]), 0)
    start, stop = typical_window(segs, [1.0] * len(segs), 3)
    assert [g.centre for g in segs[start:stop]] in ([1, 5, 3], [5, 3, 1], [3, 1, 5])
    assert start > 0


def test_soft_combination_never_fails_and_ranks_by_atoms_matched():
    s = seqs(a=[0, 0, 3, 3, 6, 6, 3, 3], b=[1, 1, 1, 4, 4, 4, 1, 1])
    al = {"a": NUMERIC, "b": NUMERIC}
    q = build_query(s, ["a", "b"], al, params=QueryParams(tolerance=0, stillness=0.0, combine="soft"))
    assert q.count(" AND ") == 1 and q.count(FALLBACK) == 2 and "_* 0+ 3+ 6+ 3+ _*" in q


@given(st.lists(st.integers(0, 9), min_size=2, max_size=40), st.lists(st.integers(0, 6), min_size=2, max_size=40),
       st.integers(0, 2), st.sampled_from(["or", "and", "soft"]), st.floats(0, 0.5))
@settings(max_examples=60, deadline=None)
def test_built_queries_always_compile(numeric, support, tol, combine, edits):
    """Whatever the performance, the text is valid in the index.query language."""
    import index.query as index_query

    n = min(len(numeric), len(support))
    s = seqs(level=numeric[:n], support=support[:n])
    al = {"level": NUMERIC, "support": SUPPORT}
    try:
        q = build_query(s, ["level", "support"], al,
                        params=QueryParams(tolerance=tol, edits=edits, combine=combine, stillness=0.0))
    except MotionkeysError:
        return  # nothing varies: reported, not a broken query
    index_query.compile_query(q, al)


def _result(mid: int, score: float, start: int = 0):
    from index.api import Result

    return Result(mid, f"m{mid}", start, start + 3, start / 10, (start + 3) / 10, score)


def test_fuse_results_rewards_motions_matching_more_atoms():
    from capture.querybuild import fuse_results

    a = [_result(1, 1.0), _result(2, 0.9), _result(2, 0.95, 5)]
    b = [_result(2, 0.8), _result(3, 1.0)]
    fused = fuse_results([a, b])
    assert [r.motion_id for r in fused] == [2, 1, 3]
    assert fused[0].score == pytest.approx((0.95 + 0.8) / 2) and fused[0].start_keyframe == 5
    assert fused[1].score == pytest.approx(0.5)


def test_search_performance_sends_one_query_per_atom():
    from capture.querybuild import search_performance
    from index.api import SearchPage

    sent = []

    def search(text, limit):
        sent.append(text)
        return SearchPage((_result(len(sent), 1.0),), 1)

    s = seqs(a=[0, 0, 3, 3, 6, 6], b=[1, 1, 4, 4, 1, 1], flat=[2] * 6)
    al = {k: NUMERIC for k in s}
    atoms, page = search_performance(search, s, ["a", "b", "flat"], al, params=QueryParams(tolerance=0, stillness=0.0))
    assert atoms == sent and len(sent) == 2  # the flat key says nothing and is not sent
    assert [r.score for r in page.results] == [0.5, 0.5]
    _, top = search_performance(search, s, ["a", "b"], al, params=QueryParams(tolerance=0, stillness=0.0), limit=1)
    assert len(top.results) == 1 and top.total == 2  # total: every motion matched, not the page


def test_plan_and_search_atoms_are_search_performance_in_two_halves():
    from capture.querybuild import plan_performance, search_atoms, search_performance
    from index.api import SearchPage

    s = seqs(a=[0, 0, 3, 3, 6, 6], b=[1, 1, 4, 4, 1, 1])
    al = {k: NUMERIC for k in s}
    p = QueryParams(tolerance=0, stillness=0.0)
    keys, atoms = plan_performance(s, ["a", "b"], al, params=p)
    assert keys == ["a", "b"] and len(atoms) == 2

    def search(text, limit):  # the first atom's search failed (None): it counts as no results
        return None if text == atoms[0] else SearchPage((_result(7, 0.8),), 1, 0, 2.5)

    page = search_atoms(search, atoms, limit=5)
    assert [(r.motion_id, r.score) for r in page.results] == [(7, 0.4)] and page.elapsed_ms == 2.5
    assert page.total == 1
    assert search_performance(search, s, ["a", "b"], al, params=p)[1].results == page.results
    with pytest.raises(MotionkeysError, match="no key"):
        plan_performance(s, ["a", "nope"], al, params=p)


def test_fusion_discounts_long_motions():
    from capture.querybuild import fuse_results

    a = [_result(0, 1.0), _result(1, 1.0)]
    lengths = np.array([400, 40, 40, 40])  # motion 0 is ten times the median
    assert [r.motion_id for r in fuse_results([a])] == [0, 1]
    fused = fuse_results([a], keyframes=lengths)
    assert [r.motion_id for r in fused] == [1, 0]
    assert fused[1].score == pytest.approx(1.0 / 10 ** 0.5)


@given(st.lists(st.integers(0, 9), min_size=3, max_size=50), st.integers(0, 2), st.integers(2, 8),
       st.sampled_from(["typical", "rare"]))
@settings(max_examples=80, deadline=None)
def test_a_performance_matches_its_own_atom(symbols, tol, max_segments, window):
    """The atom built from a sequence matches that very sequence (runs stop exactly at the
    segment boundaries, every value lies within tolerance of its segment's centre)."""
    import index.query as index_query

    s = seqs(level=symbols)
    al = {"level": NUMERIC}
    try:
        q = build_query(s, ["level"], al, params=QueryParams(tolerance=tol, max_segments=max_segments,
                                                             window=window, stillness=0.0, min_segments=1))
    except MotionkeysError:
        return
    atom = index_query.compile_query(q, al).atoms[0]
    assert atom.find(s["level"].symbols, s["level"].times), q


@pytest.mark.data
def test_bandai_clips_find_themselves_and_their_kind(shared_data):
    """On real clips: every built query is valid, finds its own clip, and the fused search
    ranks a clip of the same content above the others for a bow (the most distinct content)."""
    from capture.keyselect import KeyStats, select_keys
    from capture.querybuild import search_performance
    from index.oracle import Oracle
    from keys.extract import extract
    from keys.io import load_motion
    from keys.registry import default_registry

    names = ["bow_active_001", "bow_angry_001", "walk_active_001", "run_active_001", "byebye_active_001"]
    motions = [load_motion(shared_data / "bandai1" / "bvh" / f"dataset-1_{n}.bvh") for n in names]
    mks = [extract(m) for m in motions]
    alphabets = {k: a for k, a in default_registry().alphabets().items() if k in mks[0].sequences}
    oracle = Oracle(mks, alphabets)
    stats = KeyStats.from_motion_keys(mks, alphabets)
    for i, mk in enumerate(mks):
        keys = select_keys(mk.sequences, alphabets, stats=stats)
        q = build_query(mk.sequences, keys, alphabets, stats=stats)
        assert i in {r.motion_id for r in oracle.search(q, limit=1000).results}, q
    _, page = search_performance(lambda t, n: oracle.search(t, limit=n), mks[0].sequences, None, alphabets, stats=stats)
    ranked = [r.motion_id for r in page.results if r.motion_id != 0]
    assert ranked and ranked[0] == 1, [names[m] for m in ranked]


def test_a_rare_value_held_throughout_makes_a_one_run_atom():
    """QueryParams.single_bits: one value band over the whole span is an atom when the
    database's statistics say it is rare, and says nothing when it is common or unknown."""
    from capture.keyselect import KeyStats
    from keys.sequence import MotionKeys

    f = np.arange(80)
    db = [MotionKeys("db", 80 / 30, 30.0, {"k": KeySequence("k", f, f / 30, np.array([1] * 78 + [8, 8]))})]
    stats = KeyStats.from_motion_keys(db, {"k": NUMERIC})  # 8 holds 2 of 80 keyframes: 4.9 bits (smoothed)
    al = {"k": NUMERIC}
    p = QueryParams(tolerance=0, stillness=0.0)
    assert build_query(seqs(k=[8] * 10), ["k"], al, params=p, stats=stats) == "k: 8+"
    for common, st_ in (([1] * 10, stats), ([8] * 10, None)):  # common value; no statistics
        with pytest.raises(MotionkeysError, match="does not vary"):
            build_query(seqs(k=common), ["k"], al, params=p, stats=st_)
    with pytest.raises(MotionkeysError):  # a higher bar
        build_query(seqs(k=[8] * 10), ["k"], al, params=QueryParams(tolerance=0, stillness=0.0, single_bits=6.0),
                    stats=stats)


ACTION = Alphabet.categorical(["still", "moving"])
CLOSEST = Alphabet.categorical(["torso", "head", "left_leg", "right_leg"])


def _hands(right_moves: bool, left_moves: bool) -> dict[str, KeySequence]:
    """A wave: the right hand goes to the head and back (its arm moving), the left hand
    does the same when ``left_moves``, else hangs by the leg with its arm still."""
    wave = [0, 0, 1, 1, 1, 0, 0, 1, 1, 0]
    return seqs(**{
        "closest.right_hand": wave if right_moves else [0] * 10,
        "action.right_arm": ([0, 1, 1, 1, 1, 1, 1, 1, 1, 0] if right_moves else [0] * 10),
        "closest.left_hand": wave if left_moves else [2] * 10,
        "action.left_arm": ([0, 1, 1, 1, 1, 1, 1, 1, 1, 0] if left_moves else [0] * 10),
    })


def test_one_sided_mirror_only_when_one_limb_moves_and_the_other_is_still():
    from capture.querybuild import one_sided_mirror

    al = {"closest.right_hand": CLOSEST, "closest.left_hand": CLOSEST, "action.right_arm": ACTION,
          "action.left_arm": ACTION, "support": SUPPORT}
    one, both = _hands(True, False), _hands(True, True)
    span = (0, 9)
    assert one_sided_mirror("closest.right_hand", one, al, span) == "action.left_arm"
    assert one_sided_mirror("action.right_arm", one, al, span) == "action.left_arm"
    assert one_sided_mirror("closest.left_hand", one, al, span) is None  # its own arm is still
    assert one_sided_mirror("closest.right_hand", both, al, span) is None  # both arms move
    assert one_sided_mirror("support", one, al, span) is None  # not a limb's key
    assert one_sided_mirror("closest.right_hand", {k: v for k, v in one.items() if k != "action.left_arm"},
                            al, span) is None  # no action key to ask


def test_a_one_handed_wave_does_not_find_the_two_handed_one():
    """QueryParams.one_sided: the atom asks the still hand to stay still, so of two motions
    whose right hands do the same, the one whose left hand waves too is not found; without it
    both are."""
    from capture.querybuild import build_atoms
    from index.oracle import Oracle
    from keys.sequence import MotionKeys

    al = {"closest.right_hand": CLOSEST, "closest.left_hand": CLOSEST, "action.right_arm": ACTION,
          "action.left_arm": ACTION}
    db = [MotionKeys(n, 1 / 3, 30.0, s) for n, s in (("one", _hands(True, False)), ("both", _hands(True, True)))]
    oracle = Oracle(db, al)
    query = _hands(True, False)
    (atom,) = build_atoms(query, ["closest.right_hand"], al, params=QueryParams(max_segments=3))
    assert atom.endswith("AND action.left_arm: _* still+ @$one0 _*") and "$one0" in atom.split("AND")[0]
    assert {db[r.motion_id].name for r in oracle.search(atom, limit=10).results} == {"one"}
    (plain,) = build_atoms(query, ["closest.right_hand"], al, params=QueryParams(max_segments=3, one_sided=False))
    assert "AND" not in plain
    assert {db[r.motion_id].name for r in oracle.search(plain, limit=10).results} == {"one", "both"}


# ----------------------------------------------------------------------------- compiled == plain

def plain_active_span(sequences, stillness):
    """active_span as plain numpy (its version before it was compiled): the oracle."""
    seqs = [q.symbols for q in sequences.values() if len(q)]
    if not seqs:
        return 0, -1
    n = min(len(s) for s in seqs)
    if n < 2:
        return 0, n - 1
    sym = np.stack([s[:n] for s in seqs])
    change = np.mean(sym[:, 1:] != sym[:, :-1], axis=0)
    moving = np.flatnonzero(change >= stillness)
    if len(moving) == 0:
        return 0, n - 1
    return int(moving[0]), int(moving[-1]) + 1


@given(st.lists(st.lists(st.integers(0, 3), max_size=25), min_size=0, max_size=6),
       st.sampled_from([0.0, 0.05, 0.2, 0.5, 1.0]))
@settings(max_examples=300, deadline=None)
def test_active_span_equals_the_plain_numpy_version(keys, stillness):
    sequences = {f"k{i}": KeySequence(f"k{i}", np.arange(len(s)), np.arange(len(s)) / 30.0, np.asarray(s, dtype=np.int64))
                 for i, s in enumerate(keys)}
    assert active_span(sequences, stillness) == plain_active_span(sequences, stillness)


@given(st.lists(st.tuples(st.integers(0, 9), st.integers(1, 4)), max_size=30), st.integers(0, 3), st.integers(1, 4))
@settings(max_examples=300, deadline=None)
def test_segment_arrays_equal_the_segment_lists(runs, tol, min_run):
    from capture.keykernels import segment_arrays
    from capture.querybuild import run_segments

    s = np.repeat([v for v, _ in runs], [r for _, r in runs]).astype(np.int16) if runs else np.zeros(0, np.int16)
    want = drop_jitter(run_segments(s, tol), min_run, tol)
    low, high, start, end = segment_arrays(s, tol, min_run)
    assert [Segment(*map(int, g)) for g in zip(low, high, start, end)] == want


@given(st.lists(st.tuples(st.integers(0, 3), st.sampled_from([0.5, 1.0, 1.5, 2.25, 3.0])), max_size=25),
       st.integers(1, 5))
@settings(max_examples=300, deadline=None)
def test_compiled_typical_window_equals_typical_window(segs, max_segments):
    from capture.querybuild import typical_window_arrays

    segments = [Segment(c, c, i, i) for i, (c, _) in enumerate(segs)]
    scores = [b for _, b in segs]
    assert typical_window_arrays(np.array([c for c, _ in segs], dtype=np.int64), np.array(scores),
                                 max_segments) == typical_window(segments, scores, max_segments)


@given(st.lists(st.integers(0, 40), min_size=10, max_size=10), st.lists(st.integers(-1, 11), max_size=12),
       st.integers(0, 2))
@settings(max_examples=200, deadline=None)
def test_segment_rarities_from_the_table_equal_one_count_per_segment(counts, bounds, tol):
    from capture.keyselect import KeyStats
    from capture.querybuild import _segment_rarities, _segment_rarity

    stats = KeyStats({"k": np.asarray(counts, dtype=np.int64)}, 1)
    low = np.array(sorted(bounds)[: len(bounds) // 2], dtype=np.int64)
    high = low + np.arange(len(low)) % 3
    got = _segment_rarities("k", low, high, NUMERIC, tol, stats)
    want = [_segment_rarity("k", Segment(int(a), int(b), 0, 0), NUMERIC, tol, stats) for a, b in zip(low, high)]
    assert got.tolist() == want
    assert _segment_rarities("k", low, high, NUMERIC, tol, None).tolist() == [1.0] * len(low)


# ----------------------------------------------------------------------------- the compiled plan

#: key names the compiled plan treats apart: limbs with their action keys (one-sided mirrors)
PLAN_KEYS = ["closest.right_hand", "closest.left_hand", "action.right_arm", "action.left_arm", "disp.left_foot",
             "action.right_leg", "support", "com_disp", "shape.right_leg"]


@st.composite
def plan_cases(draw):
    """(sequences, alphabets, stats or None): 1-9 of PLAN_KEYS (dict order random) on the same
    keyframes or not, numeric or categorical alphabets (action keys with ``still``), half of
    them a one-sided performance (the left arm still throughout), now and then a key without
    an alphabet or a symbol past its alphabet, statistics with noise."""
    names = draw(st.lists(st.sampled_from(PLAN_KEYS), min_size=1, max_size=7, unique=True))
    one_sided = draw(st.booleans())  # a right hand moving, the left arm still throughout
    if one_sided:
        wave = ["closest.right_hand", "action.right_arm", "action.left_arm"]
        names = [k for k in names if k not in wave] + wave
        names = draw(st.permutations(names))
    n = draw(st.integers(0, 30))
    equal = draw(st.booleans())
    seqs, alphabets = {}, {}
    for name in names:
        alphabet = ACTION if name.startswith("action.") else draw(st.sampled_from([NUMERIC, SUPPORT, CLOSEST]))
        length = n if equal else draw(st.integers(0, 30))
        top = alphabet.size - 1 + (1 if draw(st.integers(0, 11)) == 0 else 0)
        if one_sided and name == "action.left_arm" or name.startswith("action.") and draw(st.booleans()):  # still
            sym = np.zeros(length, np.int64) + ACTION.names.index("still")
        else:
            sym = draw_run_symbols(draw, top, length, 5)
        f = np.arange(length)
        seqs[name] = KeySequence(name, f, f / 30.0, sym.astype(np.int16))
        if draw(st.integers(0, 7)) or one_sided and name in wave[1:] and draw(st.integers(0, 3)):
            alphabets[name] = alphabet
    return seqs, alphabets, draw_key_stats(draw, alphabets)


plan_params = st.builds(
    QueryParams, tolerance=st.integers(0, 2), edits=st.sampled_from([0.0, 0.5]), min_run=st.integers(1, 3),
    max_segments=st.integers(1, 5), min_segments=st.integers(1, 3),
    single_bits=st.sampled_from([0.5, 2.0, 4.0, float("inf")]), stillness=st.sampled_from([0.0, 0.05, 0.3]),
    one_sided=st.booleans(), combine=st.sampled_from(["or", "soft"]), window=st.sampled_from(["typical", "rarest"]),
    open_ends=st.booleans())


def _plan_or_error(fn):
    """The plan, or its error (a symbol past a categorical alphabet fails in writing its name)."""
    try:
        return fn()
    except (MotionkeysError, IndexError) as exc:
        return type(exc).__name__, str(exc)


@given(plan_cases(), plan_params, st.integers(1, 4))
@settings(max_examples=400, deadline=None)
def test_the_compiled_plan_equals_the_step_by_step_plan(case, params, n_keys):
    """plan_performance with automatic keys (one compiled call: span, selection, each chosen
    key's segments, window and mirror) gives the keys, atoms and errors of select_keys then
    build_atoms."""
    from capture.querybuild import _plan_performance, pack_symbols, plan_performance

    sequences, alphabets, stats = case
    got = _plan_or_error(lambda: plan_performance(sequences, None, alphabets, params=params, stats=stats,
                                                  n_keys=n_keys))
    want = _plan_or_error(lambda: _plan_performance(sequences, None, alphabets, params, stats, n_keys,
                                                    pack_symbols(sequences)))
    assert got == want


def test_the_compiled_plan_leaves_what_it_cannot_test_to_the_plain_way():
    """A symbol past its alphabet in a chosen key's segments, or an own action key without an
    alphabet (the mirror test then reads the performance), are built by build_atom; the
    compiled plan still answers, and as the step-by-step plan does."""
    from capture.keyselect import KeyStats, plan_keys
    from capture.querybuild import _plan_performance, pack_symbols, plan_performance

    still = ACTION.names.index("still")
    moving = [i for i, n in enumerate(ACTION.names) if n != "still"][0]
    perf = seqs(**{"closest.right_hand": [0, 0, 1, 1, 2, 2, 1, 1, 0, 0],
                   "action.right_arm": [still] + [moving] * 8 + [still],
                   "action.left_arm": [still] * 10})
    alphabets = {"closest.right_hand": CLOSEST, "action.left_arm": ACTION}  # own arm: no alphabet
    stats = KeyStats({k: np.ones(a.size, dtype=np.int64) for k, a in alphabets.items()}, 1)
    p = QueryParams(tolerance=0, stillness=0.0, max_segments=3)
    names, planned, span = plan_keys(perf, alphabets, stats=stats, params=p)
    assert names[planned[0, 0]] == "closest.right_hand" and planned[0, 1] == 2  # the plain mirror test
    keys, atoms = plan_performance(perf, None, alphabets, params=p, stats=stats)
    assert (keys, atoms) == _plan_performance(perf, None, alphabets, p, stats, 3, pack_symbols(perf))
    assert "AND action.left_arm: _* still+" in atoms[0]


def test_the_compiled_plan_on_bandai_clips_equals_the_step_by_step_plan(shared_data):
    """Every 6th Bandai clip with the database's own statistics, with and without them, at
    perform's and the fused search's parameters (one-sided waves among them)."""
    from capture.keyselect import KeyStats
    from capture.querybuild import _plan_performance, pack_symbols, plan_performance
    from keys.extract import extract
    from keys.io import load_motion
    from keys.registry import default_registry

    registry = default_registry()
    files = sorted((shared_data / "bandai1" / "bvh").glob("*.bvh"))[::6]
    mks = [extract(load_motion(f), registry) for f in files]
    alphabets = registry.alphabets()
    stats = KeyStats.from_motion_keys(mks, alphabets)
    mirrors = 0
    for p in (QueryParams(tolerance=1, max_segments=3), QueryParams()):
        for st_ in (stats, None):
            for mk in mks:
                s = mk.sequences
                got = _plan_or_error(lambda: plan_performance(s, None, alphabets, params=p, stats=st_))
                assert got == _plan_or_error(lambda: _plan_performance(s, None, alphabets, p, st_, 3, pack_symbols(s)))
                mirrors += "still+ @$one" in str(got)
    assert mirrors

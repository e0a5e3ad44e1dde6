"""Prepared atoms: the fixed shape of the atoms a performance sends, matched without the
general compile.

``capture.querybuild`` writes most of a fused search's atoms in one shape: a key, then one
to a few unbounded runs of a value, a categorical name or a tolerance band
(``action.head: still+ moving+ still+``, ``disp.head: (0~1)+ (4~1)+ (0~1)+``). For a query
that is one such atom on a key of few runs (``index.engine.SCAN_ALL_RUNS``: every key of a
small database, bandai1's 174 clips), the general path parses the text, validates and
compiles it, builds its chain's tables (``chain.chain_spec``) and scans every motion's runs
with ``walk.scan_single_piece``, then takes each motion's best match (``walk.best_per_motion``)
and rounds its score. Each step is near its Python floor, and together they are ~70 us of
which the scan is 12. Here the shape is recognised from the text itself (one regular
expression, the values looked up in the key's alphabet), and the tables, the scan, the best
match per motion and the rounding are one compiled call (:func:`_scan_best`: the scan of
``walk.scan_single_piece`` written out for this shape, the same statements in the same
order), ~16 us in all, so the result is the general path's, row for row
(tests/test_s7_prepared.py holds the kernel to the chain matcher's kernels on random run
arrays, and the whole path to ``Index.motion_best`` and the fused search on random atoms
and databases). ``index.fuse.fuse_search`` asks it first for every text atom on an
``index.engine.Index``.

Nothing is kept between queries: a text of this shape is read afresh every time (what a
new performance sends), only the shape's reader is made once. Any text that is not exactly
of the shape, any value the alphabet does not hold, a key of many runs or a handful of
motions, goes to the general path (:func:`motion_best` returns None), which also raises
every error, so an error names the atom as it always did.
"""
from __future__ import annotations

import re
import time
from typing import NamedTuple

import numpy as np
from numba import njit

from index.fuse import _round6
from index.query.chain import ANCHOR_MIN_RUNS, GAP_WEIGHT, TOLERANCE_WEIGHT, ChainMatches, lut_width
from index.query.errors import QueryTimeout
from index.query.evaluate import CHAIN_MIN_MOTIONS_ALONE, MAX_RESULTS, _ChainHits, chain_motion_best
from index.query.validate import MAX_REPEAT

#: elements of a prepared atom, at most (perform writes 1-3; more: the general path)
MAX_ELEMENTS = 32

_KEYWORD = r"(?:AND|OR|NOT|WITHIN)"
_NAME = r"[A-Za-z][A-Za-z0-9_.\-]*"  # parse._WORD's identifier (a keyword is refused where it stands)
_ELEMENT = rf"(?:(?!{_KEYWORD}\+){_NAME}|\d+|\(\d+~\d+\))\+"
#: the whole shape: ``key: E+ E+ ...``, one space between elements, nothing else
_SHAPE = re.compile(rf"(?!{_KEYWORD}:){_NAME}: (?:{_ELEMENT} )*{_ELEMENT}")


class PreparedAtom(NamedTuple):
    """An atom of the prepared shape, as read from its text: its key and its elements'
    texts without their ``+`` (each a name, an integer or ``(center~eps)``)."""

    key: str
    elements: list


def read_shape(text: str) -> PreparedAtom | None:
    """The prepared atom of ``text``, or None when the text is not exactly of the shape
    ``key: E+ E+ ...`` (``E``: a name, an integer or ``(c~e)``; single spaces; 1 to
    ``MAX_ELEMENTS`` elements). What the values mean is the alphabet's (:func:`spec_of`)."""
    if _SHAPE.fullmatch(text) is None:
        return None
    key, body = text.split(": ", 1)  # (a key holds no ':', an element no space)
    tokens = body[:-1].split("+ ")  # (every element ends with '+': the shape says so)
    if len(tokens) > MAX_ELEMENTS:
        return None
    return PreparedAtom(key, tokens)


def spec_of(atom: PreparedAtom, alphabet) -> np.ndarray | None:
    """int64 ``[4 E]``: per element (in order) the least and greatest symbol of its set, its
    tolerance center (-1: none measured) and eps, as ``validate.symbol_set`` and
    ``chain.chain_spec`` make them of the element; None when a value is not the alphabet's (a
    name on a numeric key, a symbol or band outside it: the general path's error)."""
    names, size = alphabet.names, alphabet.size
    flat: list = []
    put = flat.extend
    for tok in atom.elements:
        c = tok[0]
        if names is not None:  # categorical: names only
            if c == "(" or c.isdigit() or tok not in names:
                return None
            v = names.index(tok)
            put((v, v, -1, 0))
        elif c == "(":  # a tolerance band (c~e): the symbols within e of c, in the alphabet
            i = tok.index("~")
            c, e = int(tok[1:i]), int(tok[i + 1:-1])
            if c >= size or e > MAX_REPEAT:
                return None
            put((c - e if c > e else 0, c + e if c + e < size else size - 1, c if e else -1, e))
        elif c.isdigit():  # an integer symbol
            v = int(tok)
            if v >= size:
                return None
            put((v, v, -1, 0))
        else:  # a name on a numeric key
            return None
    return np.array(flat, dtype=np.int64)


@njit(cache=True, nogil=True)
def _scan_best(run_offsets, sym, start, symbols, offsets, spec, width, gap_weight, tol_weight):  # pragma: no cover
    """The prepared atom ``spec`` (:func:`spec_of`) matched in every motion, in one call:
    what ``chain.match_chain`` does for such a chain over few runs (``walk.scan_single_piece``:
    from the first run of every stretch of the first element's set, ``walk.set_runs``, the
    walk, rule 1, the score and the element spans of ``walk.single_piece``), then each
    motion's best match (``walk.best_per_motion``, on the scores rounded as numpy's
    ``round(6)``) and those scores rounded as Python rounds (``fuse.round_scores``).

    Written out for this shape (every element an unbounded run ``S+``, one piece, no
    labels or constraints): the stretch starts are walked as they are found, so none of
    the scan's intermediate arrays is made; the statements are ``single_piece``'s for
    ``maxs`` -1 and ``mins`` 1, in the same order, so every float is the same
    (tests/test_s7_prepared.py holds it to those kernels and to the general path).

    Returns (int64 ``[3 + 2E, n]``: every match's motion, start and end, its elements'
    starts and ends (the scan's rows, in order); float64 ``[n]`` their scores; int64 ``[5,
    m]``: per matched motion its best row, the motion, that match's start and end, the
    keyframes all its matches cover; float64 ``[m]`` the best scores rounded; whether the
    rounding was done). (Few arrays: each returned costs a boxing.)"""
    E = spec.shape[0] // 4
    luts = np.zeros((E, width), dtype=np.bool_)
    centers = np.empty(E, dtype=np.int64)
    eps = np.empty(E, dtype=np.float64)
    for e in range(E):
        for v in range(spec[4 * e], spec[4 * e + 1] + 1):
            luts[e, v] = True
        centers[e] = spec[4 * e + 2]
        eps[e] = spec[4 * e + 3]
    M = run_offsets.shape[0] - 1
    n = 0  # stretch starts (set_runs' count): a bound on the matches
    for mo in range(M):
        prev = False
        for r in range(run_offsets[mo], run_offsets[mo + 1] - 1):
            inn = luts[0, sym[r]]
            if inn and not prev:
                n += 1
            prev = inn
    rows = np.empty((3 + 2 * E, n), dtype=np.int64)
    score = np.empty(n, dtype=np.float64)
    dev = np.empty(E, dtype=np.int64)
    k = 0
    for mo in range(M):
        prev = False
        prev_end = -1
        base = offsets[mo]
        for r0 in range(run_offsets[mo], run_offsets[mo + 1] - 1):
            inn = luts[0, sym[r0]]
            fresh = inn and not prev
            prev = inn
            if not fresh:
                continue
            p = np.int64(start[r0])
            r = r0
            lo = p
            good = True
            for e in range(E):
                rows[3 + e, k] = p
                t = 0
                d = 0
                c = centers[e]
                while luts[e, sym[r]]:  # (an unbounded run takes whole runs: it ends where its set does)
                    rend = np.int64(start[r + 1])
                    take = rend - p
                    if c >= 0:
                        v = sym[r] - c
                        d += take * (v if v >= 0 else -v)
                    t += take
                    p += take
                    r += 1
                rows[3 + E + e, k] = rows[3 + e, k] + t
                dev[e] = d
                if t < 1:
                    good = False
                    break
            if not good:
                continue
            # rule 1: leftmost, non-overlapping; a match whose interval of starts [lo, hi]
            # reaches past the previous match's end starts there (its first element shrinks)
            hi = lo + (rows[3 + E, k] - rows[3, k]) - 1
            q = lo
            if lo < prev_end:
                if hi < prev_end:
                    continue
                q = prev_end
                rows[3, k] = q
                if centers[0] >= 0:
                    d = 0
                    for x in range(q, rows[3 + E, k]):
                        v = np.int64(symbols[x]) - centers[0]
                        d += v if v >= 0 else -v
                    dev[0] = d
            prev_end = p
            tol = 0.0
            for e in range(E):
                if eps[e] > 0:
                    tol = tol + dev[e] / eps[e]
            penalty = gap_weight * 0 + tol_weight * tol + 0.0
            s = 1.0 - penalty / (p - q)
            score[k] = s if s > 0.0 else 0.0
            rows[0, k] = mo
            rows[1, k] = q - base
            rows[2, k] = p - 1 - base
            for e in range(E):
                rows[3 + e, k] -= base
                rows[3 + E + e, k] -= base + 1
            k += 1
    if k < n:  # (a compact copy: the page's gathers take C-contiguous rows)
        rows = rows[:, :k].copy()
        score = score[:k].copy()
    # each motion's best row: best_per_motion's order (rounded score down, longer, earlier)
    g = 0
    for i in range(k):
        if i == 0 or rows[0, i] != rows[0, i - 1]:
            g += 1
    best = np.zeros((5, g), dtype=np.int64)
    top = np.empty(g, dtype=np.float64)
    j = -1
    nb = 0.0
    for i in range(k):
        ni = -(np.rint(score[i] * 1e6) / 1e6)  # numpy's round(6): rint(x * 10 ** 6) / 10 ** 6
        if i == 0 or rows[0, i] != rows[0, i - 1]:
            j += 1
            best[0, j] = i
            nb = ni
        else:
            b = best[0, j]
            if ni < nb or (ni == nb and (rows[1, i] - rows[2, i] < rows[1, b] - rows[2, b] or (
                    rows[1, i] - rows[2, i] == rows[1, b] - rows[2, b] and rows[1, i] < rows[1, b]))):
                best[0, j] = i
                nb = ni
        best[4, j] += rows[2, i] - rows[1, i] + 1
    ok = True
    for j in range(g):
        b = best[0, j]
        best[1, j] = rows[0, b]
        best[2, j] = rows[1, b]
        best[3, j] = rows[2, b]
        # rounded as Python rounds (fuse.round_scores: 0 kept as it is, the rest by fuse._round6,
        # inlined: a compiled call into another module's cache could outlive an edit of it)
        top[j] = v = score[b]
        if v != 0.0:
            top[j], exact = _round6(v)
            ok = ok and exact
    return rows, score, best, top, ok


class _AtomRef(NamedTuple):
    """What a chain atom's page needs of its atom (``evaluate._ChainPage``): its key and
    its index in the query (a prepared query is one atom: 0)."""

    key: str
    index: int


#: element paths of a sequence's top-level items (``compile._PATHS``: "0", "1", ...)
_PATHS = tuple(str(i) for i in range(MAX_ELEMENTS))


def motion_best(text: str, alphabets: dict, source, deadline: float | None, scan_all_runs: int):
    """``CompiledQuery.motion_best`` of the one-atom query ``text`` on ``source`` (an
    ``index.engine.IndexSource``: ``files``, ``ensure_sound``, ``run_arrays``,
    ``motion_name``) when the text is a prepared atom (:func:`read_shape`) on a key of at
    most ``scan_all_runs`` run positions (``index.engine.SCAN_ALL_RUNS``), over which the
    general path scans every motion; else None (the caller takes the general path, which
    also raises every error). ``deadline``: a ``time.monotonic()`` value, checked before and
    after the scan (``QueryTimeout``, as ``chain.match_chain`` checks it)."""
    atom = read_shape(text)
    if atom is None:
        return None
    key = atom.key
    alphabet = alphabets.get(key)
    if alphabet is None or key not in source.files.keys:
        return None
    spec = spec_of(atom, alphabet)
    if spec is None:
        return None
    source.ensure_sound(key)  # (the general path's bounds check, once per key)
    ra = source.run_arrays(key)
    motions = len(ra.run_offsets) - 1
    # (the general path's conditions for one compiled scan of every motion: a small key,
    # enough motions to match as arrays, few runs)
    if len(ra.sym) > scan_all_runs or motions < CHAIN_MIN_MOTIONS_ALONE or len(ra.sym) - motions > ANCHOR_MIN_RUNS:
        return None
    if deadline is not None and time.monotonic() > deadline:
        raise QueryTimeout(f"query ran past its time budget matching key {key!r}")
    rows, score, best, rounded, ok = _scan_best(ra.run_offsets, ra.sym, ra.start, ra.symbols, ra.offsets, spec,
                                                lut_width(alphabet.size), GAP_WEIGHT, TOLERANCE_WEIGHT)
    if deadline is not None and time.monotonic() > deadline:
        raise QueryTimeout(f"query ran past its time budget matching key {key!r}")
    if score.shape[0] > MAX_RESULTS:
        return None  # (the general path's QueryLimitError)
    if not ok:  # a score out of the compiled rounding's range: Python's round
        rounded = np.array([round(x, 6) for x in score[best[0]].tolist()], dtype=np.float64)

    def found() -> _ChainHits:  # the matches as the general path holds them, made when a page is read
        E = len(spec) // 4
        if E > 1:  # a sequence: every element reported, under its path
            es, ee = rows[3:3 + E], rows[3 + E:]
            cm = ChainMatches(rows[0], rows[1], rows[2], score, [(_PATHS[k], es[k], ee[k]) for k in range(E)], [], [],
                              (es, ee))
        else:  # one element is the whole atom: nothing more reported
            cm = ChainMatches(rows[0], rows[1], rows[2], score, [], [], [], None)
        return _ChainHits(_AtomRef(key, 0), cm, ra)

    return chain_motion_best(found, score.shape[0], source.motion_name, best[0], best[1], rounded, best[2], best[3],
                             best[4])


def warm_up(kinds=None) -> None:
    """Compile (or load) :func:`_scan_best` for the argument types an index passes (``kinds``
    as ``walk.warm_up``'s: (run text dtype, keyframe symbols dtype, writable); default uint8
    and uint16, writable and read-only), with int32 run starts (built in memory)."""
    if kinds is None:
        kinds = [(dt, dt, w) for dt in (np.uint8, np.uint16) for w in (True, False)]
    start = np.array([0, 1, 1], dtype=np.int32)
    spec = np.array([0, 0, -1, 0], dtype=np.int64)
    for dt, sdt, writable in kinds:
        # (one motion of one run: run text, keyframe symbols, keyframe and run offsets)
        arrays = (np.zeros(2, dtype=dt), np.zeros(1, dtype=sdt), np.array([0, 1], dtype=np.int64),
                  np.array([0, 2], dtype=np.int64))
        for a in arrays:
            a.flags.writeable = writable
        sym, symbols, offsets, run_offsets = arrays
        _scan_best(run_offsets, sym, start, symbols, offsets, spec, 2, 0.5, 0.5)

"""Vectorised matching of *chain* atoms over many motions at once.

Most atoms a user or a performance writes are chains: elements one after the other, each a
single keyframe of a value set (``BF``, ``[LF RF]``, ``(4~1)``, ``2..5``) or a possessive
repetition of one (``BF+``, ``(4~1)+``, ``[LF RF]{2,3}``), optionally tagged (``$a``,
``@0.5s``, ``@#3``, ``@$a``), cut into pieces by unbounded gaps (``_*``, ``_+``, ``_{m,}``),
with open ends. For those, the rules of docs/query-language.md ("Semantics of an atom")
can be followed with array operations over the key's *runs* instead of a regular expression
per motion, so the cost follows the places where the atom can start, not the motions:

- A piece matches at a place or not, independently of where the scan came from (rule 3),
  and from every place inside one maximal stretch of its first element's set (when that
  element is an unbounded repetition ``S{m,}``) it matches the same way: the repetition
  takes the rest of the stretch. So a piece's matches are *intervals* of starts
  ``[lo, hi]`` with one end each; elsewhere single places.
- The stretch starts are found from the suffix index (the last run of a stretch followed by
  a run of the next element's set outside it: a two-run factor, at the piece's rarest such
  boundary) or, when fewer, from the runs of the candidate motions; the pieces are then
  walked forward run by run from every start (``index.query.walk``, compiled).
- A time constraint or a label that rejects a match at the start of an interval rejects it
  at every later start of the interval (the first element's span only shrinks), so the
  scan's "try one keyframe later" never finds another match there. The leftmost,
  non-overlapping selection is then a comparison of each match with the previous one, and
  where a match's interval begins inside the previous match (overlapping sets), it starts
  where the previous one ended (one compiled pass; row by row with the constraints checked
  again when the first element carries one).

The results are the plain matcher's (``CompiledAtomic.find``), score and elements included;
tests/test_chain.py holds the two equal on random data.
"""
from __future__ import annotations

import functools
import itertools
import mmap
import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from index.query import ast, deep
from index.query.errors import QueryLimitError, QueryTimeout
from index.query.regexgen import split_at_gaps
from index.query.sets import sorted_unique
from index.query.walk import (anchor_walk, greedy_rows, marked_keys, marked_runs, motion_of, plain_chain,
                              run_keyframes, run_starts, runs_chain, scan_single_piece, set_runs, single_piece,
                              split_keys, walk_rows)

#: score weights: the same as compile.py's (imported there from here would be circular)
GAP_WEIGHT = 0.5
TOLERANCE_WEIGHT = 0.5


class Element(NamedTuple):
    """One element of a chain: ``min..max`` keyframes (possessive) of the set ``lut``.
    (A named tuple: a query's chain makes one per element, at a third of a frozen
    dataclass's cost; never compared or hashed, as its table is an array.)

    lut: bool ``[lut_width(size)]``, indexed by a run value of the key's run text (the
    entries from ``size`` on are False: the separator, the dtype's maximum, stands for "past
    the end");
    path: the element's tree path when reported, else None; tol: (center, eps) when its
    keyframes' distance to ``center`` counts against the score; label/at: as ``ast.Tagged``.
    """

    lut: np.ndarray
    symbols: frozenset
    min: int
    max: int | None
    path: str | None
    tol: tuple | None
    label: str | None
    at: tuple

    @property
    def unbounded(self) -> bool:
        return self.max is None


@dataclass(frozen=True)
class Piece:
    """A gap-free stretch of elements; ``gap_min``/``gap_path``: the unbounded gap before it.
    ``kernel``: the elements as ``walk.walk_rows`` takes them (luts, mins, maxs, centers);
    ``luts`` when given is that table already (``[len(elements), lut_width]``, each
    element's ``lut`` a row of it: ``chain_spec`` makes them so), else stacked here."""

    elements: tuple
    gap_min: int
    gap_path: str | None
    luts: np.ndarray | None = field(default=None, repr=False, compare=False)
    kernel: tuple = field(init=False, repr=False, compare=False)
    #: float64 ``[E]`` each element's tolerance ``eps`` where it is measured, else 0
    tol_eps: np.ndarray = field(init=False, repr=False, compare=False)
    #: no element carries a label or an ``@`` constraint
    plain: bool = field(init=False, repr=False, compare=False)
    #: int64 ``[3, E]``: ``kernel``'s mins, maxs and centers as the rows of one array
    ints: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        els = self.elements
        luts = self.luts if self.luts is not None else np.stack([e.lut for e in els])
        # (one array for the three integer rows: each row is a C-contiguous int64 vector)
        ints = np.array([[e.min for e in els], [-1 if e.max is None else e.max for e in els],
                         [e.tol[0] if e.tol is not None else -1 for e in els]], dtype=np.int64)
        object.__setattr__(self, "ints", ints)
        object.__setattr__(self, "kernel", (luts, ints[0], ints[1], ints[2]))
        object.__setattr__(self, "tol_eps", np.array([e.tol[1] if e.tol is not None else 0 for e in els],
                                                     dtype=np.float64))
        object.__setattr__(self, "plain", all(e.label is None and not e.at for e in els))

    @classmethod
    def made(cls, elements: tuple, gap_min: int, gap_path: str | None, luts: np.ndarray, ints: np.ndarray,
             tol_eps: np.ndarray, plain: bool) -> "Piece":
        """A piece whose derived fields the caller has already (``chain_spec``: the same
        values ``__post_init__`` works out from ``elements``), set without working them out
        again."""
        p = object.__new__(cls)
        p.__dict__.update(elements=elements, gap_min=gap_min, gap_path=gap_path, luts=luts, ints=ints,
                          kernel=(luts, ints[0], ints[1], ints[2]), tol_eps=tol_eps, plain=plain)
        return p

    @functools.cached_property
    def run_factor(self) -> tuple | None:
        """The runs a match of this piece covers, in order, when every element is one value
        (``(frozenset({v}), ...)``, consecutive equal values one run), else None.

        Each element takes at least one keyframe of its value and neighbouring runs differ,
        so the elements of one value in a row lie in one run and the next value starts the
        next run: a match starts in the first run of an occurrence of this factor, and the
        suffix index lists every such occurrence (``piece_starts`` with ``motions=None``)."""
        vals: list = []
        for e in self.elements:
            if len(e.symbols) != 1:
                return None
            (v,) = e.symbols
            if not vals or vals[-1] != v:
                vals.append(v)
        return tuple(frozenset((v,)) for v in vals)

    @functools.cached_property
    def run_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(least, most) int64 ``[len(run_factor)]``: the keyframes each run of ``run_factor``
        must hold for a match (its elements' minimums and maximums summed, -1: any number;
        the first and last run only need the least), when that says more than "at least one
        each"; else None (unbounded runs ``a+ b+``, or not single values)."""
        f = self.run_factor
        if f is None or len(f) < 2:
            return None
        least, most = [], []
        prev = None
        for e in self.elements:
            if e.symbols != prev:
                least.append(0)
                most.append(0)
                prev = e.symbols
            least[-1] += e.min
            most[-1] = -1 if most[-1] < 0 or e.max is None else most[-1] + e.max
        inner_free = all(m < 0 for m in most[1:-1]) and all(x <= 1 for x in least)
        if inner_free:
            return None
        return np.array(least, dtype=np.int64), np.array(most, dtype=np.int64)

    @functools.cached_property
    def lead_span(self) -> tuple[int, int]:
        """(least, most) keyframes the elements of the first value take together when the
        piece goes on to another value (``run_factor`` of two runs or more): they must end
        where their run ends, so a match starts that many keyframes before the end of its
        first run; most -1: unbounded (from the run's start). A piece of one value: (the
        elements' least keyframes, -1), anywhere that leaves them room in the run; (1, -1)
        when not single values."""
        f = self.run_factor
        if f is None:
            return 1, -1
        if len(f) == 1:
            return max(sum(e.min for e in self.elements), 1), -1
        lo = hi = 0
        for e in self.elements:
            if e.symbols != f[0]:
                break
            lo += e.min
            hi = -1 if hi < 0 or e.max is None else hi + e.max
        return lo, hi


@dataclass(frozen=True)
class ChainSpec:
    """A chain atom: its pieces, open-end minimums (keyframes needed before / after)."""

    pieces: tuple
    before: int
    after: int
    size: int

    @property
    def elements(self) -> list[Element]:
        return [e for p in self.pieces for e in p.elements]

    @property
    def plain(self) -> bool:
        """No labels, ``@`` constraints or open-end minimums: ``walk.single_piece`` (one piece)
        or ``walk.plain_chain`` (several) match it in one compiled pass."""
        return not self.before and not self.after and all(p.plain for p in self.pieces)

    @functools.cached_property
    def whole_runs(self) -> np.ndarray | None:
        """int64 ``[P]``: each piece's runs, when every element is one unbounded run of one
        value with no tolerance measured (``v+``) and a piece's neighbouring values differ
        (``3+ 0+ 7+ _* 0+ 3+ 0+``): then each element is one whole run of its piece's run
        factor's occurrence (``walk.runs_chain``); else None."""
        if not self.plain:
            return None
        for p in self.pieces:
            prev = None
            for e in p.elements:
                if e.min != 1 or e.max is not None or e.tol is not None or len(e.symbols) != 1 or e.symbols == prev:
                    return None
                prev = e.symbols
        return np.array([len(p.elements) for p in self.pieces], dtype=np.int64)

    @functools.cached_property
    def chain_kernel(self) -> tuple:
        """Every piece's ``kernel`` and ``tol_eps`` concatenated, the pieces' element bounds and
        gap minimums: ``walk.plain_chain``'s arguments (made on first use)."""
        ps = self.pieces
        ints = np.concatenate([p.ints for p in ps], axis=1)  # (C order: each row contiguous)
        bounds = np.array([0, *itertools.accumulate(len(p.elements) for p in ps)], dtype=np.int64)
        return (np.concatenate([p.kernel[0] for p in ps]), ints[0], ints[1], ints[2],
                np.concatenate([p.tol_eps for p in ps]), bounds, np.array([p.gap_min for p in ps], dtype=np.int64))


_LEAF = (ast.Value, ast.Range, ast.Tolerance, ast.Set)


@functools.lru_cache(maxsize=None)
def lut_width(size: int) -> int:
    """Entries of an element's table over run values: every value of the run text's dtype
    (``index.suffix.text_dtype``), separator included, so the compiled walk can index it by
    any run value without a bounds check."""
    from index.suffix import text_dtype

    return int(np.iinfo(text_dtype(size)).max) + 1


def _shape(node) -> tuple | None:
    """(label, at, leaf, min, max) of a chain element, or None when ``node`` is not one."""
    label, at = None, ()
    if isinstance(node, ast.Tagged):
        label, at, node = node.label, node.at, node.item
    if isinstance(node, _LEAF):
        item, lo, hi = node, 1, 1
    elif isinstance(node, ast.Repeat) and isinstance(node.item, _LEAF) and node.min >= 1:
        item, lo, hi = node.item, node.min, node.max
    else:
        return None
    if hi is not None and hi < lo:
        return None
    return label, at, item, lo, hi


def is_chain(items: list) -> bool:
    """Whether ``chain_spec(items, ...)`` is a chain (not None), without building it."""
    pieces, _ = split_at_gaps(items)
    return all(chunk and all(_shape(it) is not None for _, it in chunk) for chunk in pieces)


def _split_untagged(items: list) -> tuple[list, list] | None:
    """``split_at_gaps(items)`` with each element already in ``_shape``'s form, in one pass,
    when every item is an untagged repetition of a leaf (``v+``, ``[1 2]{2,3}``) or an
    unbounded gap (``_*``, ``_+``, ``_{m,}``: consecutive ones merge, the first one's path
    kept); None for anything else (a tag, a single keyframe, a bounded gap), which the
    general reading takes."""
    R, A, leaves = ast.Repeat, ast.Any, _LEAF
    pieces: list = [[]]
    gaps: list = [(0, None)]
    prev_gap = False
    for path, it in items:
        if type(it) is not R:
            return None
        sub = it.item
        if type(sub) is A:
            if it.max is not None:
                return None
            if prev_gap:
                gaps[-1] = (gaps[-1][0] + it.min, gaps[-1][1])
            else:
                pieces.append([])
                gaps.append((it.min, path))
            prev_gap = True
            continue
        lo, hi = it.min, it.max
        if type(sub) not in leaves or lo < 1 or (hi is not None and hi < lo):
            return None
        prev_gap = False
        pieces[-1].append((path, (None, (), sub, lo, hi)))
    return pieces, gaps


def chain_spec(items: list, sets: dict, size: int, before: int, after: int) -> ChainSpec | None:
    """The chain form of an atom's core (``items``: (path, node) of its top level, as
    ``CompiledAtomic._top_items``), or None when the core is not a chain. Unbounded gaps
    and bounded gaps next to them merge into one gap (``regexgen.split_at_gaps``, as the
    plain matcher's pieces).

    Built in one pass over the elements (a query's chain is made on its first use): one
    table for every element (``[E, lut_width]``, each piece's a block of its rows) and one
    array of the integer rows, filled as the elements are read, so ``ChainSpec.chain_kernel``
    is those arrays as they are; each piece's ``run_factor`` (and ``run_bounds`` when every
    element is ``v+``) and the chain's ``whole_runs`` are worked out on the way, as their
    properties would (``Piece.made``, ``ChainSpec.made``)."""
    split = _split_untagged(items)
    if split is None:  # (tags, bounded gaps, single keyframes: the general reading)
        pieces, gaps = split_at_gaps(items)
        shapes = None
    else:
        pieces, gaps = split
        shapes = pieces
    width = lut_width(size)
    E = 0
    for chunk in pieces:
        if not chunk:
            return None
        E += len(chunk)
    luts = np.zeros((E, width), dtype=bool)  # one row per element, piece after piece
    flat = luts.reshape(-1)
    ints: list = [0] * (3 * E)  # mins, maxs, centers
    eps = [0.0] * E
    Tol = ast.Tolerance
    shaped = []  # per piece: its elements' (path, label, at, item, lo, hi, symbols)
    g = 0
    whole = True  # every element ``v+`` of one value, neighbours in a piece different
    for chunk in pieces:
        rows = []
        prev = None
        for path, node in chunk:
            shape = _shape(node) if shapes is None else node
            if shape is None:
                return None
            label, at, item, lo, hi = shape
            sym = sets[id(item)]
            if type(sym) is not frozenset:
                sym = frozenset(sym)
            base = g * width
            for x in sym:
                if 0 <= x < size:
                    flat[base + x] = True
            if type(item) is Tol and item.eps > 0:
                ints[2 * E + g] = item.center
                eps[g] = item.eps
                whole = False
            else:
                ints[2 * E + g] = -1
            ints[g] = lo
            ints[E + g] = -1 if hi is None else hi
            if whole and (lo != 1 or hi is not None or len(sym) != 1 or sym == prev or label is not None or at):
                whole = False
            prev = sym
            rows.append((path, label, at, item, lo, hi, sym))
            g += 1
        shaped.append(rows)
    ints_a = np.array(ints, dtype=np.int64).reshape(3, E)
    eps_a = np.array(eps, dtype=np.float64)
    out = []
    b0 = 0
    lut_rows = list(luts)  # (each element's row of the table, made at once)
    new_element = tuple.__new__  # (an Element from its fields in order, without its keyword __new__)
    for rows, (gmin, gpath) in zip(shaped, gaps):
        b1 = b0 + len(rows)
        els = []
        plain = True
        vals: list | None = []  # the run factor's values (None: not single values)
        free = True  # every element ``v+`` (then no run bounds)
        for i, (path, label, at, item, lo, hi, sym) in enumerate(rows):
            tol = (item.center, item.eps) if eps[b0 + i] > 0 else None
            if label is not None or at:
                plain = False
            if lo != 1 or hi is not None:
                free = False
            if vals is not None:
                if len(sym) != 1:
                    vals = None
                elif not vals or vals[-1] != sym:
                    vals.append(sym)
            els.append(new_element(Element, (lut_rows[b0 + i], sym, lo, hi, path or None, tol, label, tuple(at))))
        whole_chain = len(shaped) == 1
        piece = Piece.made(tuple(els), gmin, gpath, luts if whole_chain else luts[b0:b1],
                           ints_a if whole_chain else ints_a[:, b0:b1].copy(),  # (each row contiguous)
                           eps_a if whole_chain else eps_a[b0:b1], plain)
        if vals is not None:
            piece.__dict__["run_factor"] = tuple(vals)
            if free and len(vals) == len(rows):
                # (``run_bounds``: a run per element, "at least one keyframe" says nothing more)
                piece.__dict__["run_bounds"] = None
        out.append(piece)
        b0 = b1
    spec = ChainSpec(tuple(out), before, after, size)
    # (``chain_kernel``'s concatenations are these arrays: the pieces' blocks, in order)
    P = len(shaped)
    # (one array for the pieces' bounds, gap minimums and run counts: ``chain_kernel``'s
    # and ``whole_runs``' are views of it)
    lens = [len(r) for r in shaped]
    small = np.array([0, *itertools.accumulate(lens), *(gm for gm, _ in gaps), *lens], dtype=np.int64)
    spec.__dict__["chain_kernel"] = (luts, ints_a[0], ints_a[1], ints_a[2], eps_a, small[:P + 1],
                                     small[P + 1:2 * P + 1])
    spec.__dict__["whole_runs"] = small[2 * P + 1:] if whole and not before and not after else None
    return spec


@dataclass
class RunArrays:
    """One key of a database as its run text: every motion's runs, then a separator, motion
    after motion (``T = R + M`` positions for ``R`` runs and ``M`` motions) — the key's suffix
    index's text (index/suffix.py), whose positions the anchors are.

    sym: uint8 ``[T]`` (uint16 for alphabets of 255 symbols or more, ``suffix.text_dtype``) run
    values, the dtype's maximum at separators (no element's set holds it, so a walk stops at
    the end of its motion by itself); from an index, its memory-mapped text itself, shared by
    every process. start: int32 ``[T + 1]`` (int64 from 2^31 keyframes) first keyframe of each
    run (a separator: its motion's end; ``start[T] = N``), the one array built per process
    (4 bytes per run position); run_offsets: int64 ``[M + 1]`` (motion ``m``'s runs are
    ``[run_offsets[m], run_offsets[m + 1] - 1)``, then its separator; an index's own array);
    a position's motion is ``motion_of``. offsets: int64 ``[M + 1]`` keyframe offsets;
    symbols: the keyframe symbols ``[N]``; times: float64 ``[N]`` seconds into each motion;
    counts: int64 ``[size]`` keyframes holding each value (counted while the starts are made).
    anchors: optional ``(factor, mask) -> positions`` (int32 or int64; a superset of the run
    positions where a factor of run sets starts in the motions of ``mask``, bool ``[M]``, from
    a suffix index, whose motion per suffix filters them in suffix order, without a random
    access per position) and ``anchor_count`` (the factor's size over all motions, cheap) to
    choose between it and the candidate motions' runs; ``occurrences`` (optional, with
    them): ``(factor, mask=None, bounds=None) -> (positions, motions)``, every run position
    where a factor of run sets starts and its motion, in any order (``starts_from_index``),
    only those in the motions of ``mask`` when given, and with ``bounds``
    (``Piece.run_bounds``) any that cannot hold them may be left out; ``occurrence_rows``
    (optional, with it): ``(factor, mask, bounds, mark, packed) -> int64`` the same
    occurrences in one compiled pass, as ``position << 32 | motion`` when ``packed``, else
    positions, their motions set in ``mark`` (bool ``[M]``) when given
    (``suffix.occurrence_rows``; ``_listed`` makes them from ``occurrences`` without it).
    """

    sym: np.ndarray
    start: np.ndarray
    run_offsets: np.ndarray
    offsets: np.ndarray
    symbols: np.ndarray
    times: np.ndarray
    size: int
    counts: np.ndarray | None = None
    anchors: Callable | None = None
    anchor_count: Callable | None = None
    occurrences: Callable | None = None
    occurrence_rows: Callable | None = None
    #: optional ``(factors, bounds, order=None) -> (key, positions, bounds)``: several
    #: factors' occurrences in the motions holding all of them (``suffix.joined_rows``, with
    #: its ``rp``/``bp`` made from each factor's trie ranges and ``Piece.run_bounds``; listed
    #: rarest first when no ``order`` is given)
    joined_rows: Callable | None = None
    #: optional ``index.query.deep.DeepAnchors`` of the key's suffix index: a piece's stretch
    #: starts from the suffix array descended along the piece (``_anchored_starts``)
    deep: object | None = None
    _time_cache: dict = field(default_factory=dict)

    def motion_of(self, runs: np.ndarray) -> np.ndarray:
        """The motion (int64) of each run position in ``runs`` (fastest sorted; compiled)."""
        return motion_of(self.run_offsets, np.asarray(runs, dtype=np.int64))

    def run_start(self, runs: np.ndarray) -> np.ndarray:
        """``start[runs]`` as int64 (positions go on into int64 arithmetic)."""
        return self.start[runs].astype(np.int64)

    @classmethod
    def from_symbols(cls, symbols: np.ndarray, offsets: np.ndarray, times: np.ndarray, size: int, *,
                     text: np.ndarray | None = None, run_offsets: np.ndarray | None = None,
                     run_len: np.ndarray | None = None, **kw) -> "RunArrays":
        """The run arrays of keyframe ``symbols`` ``[N]`` with motion ``offsets`` ``[M + 1]``.

        text, run_offsets, run_len: the key's suffix-index run text, run offsets and run
        lengths (``KeySuffixIndex``), used as they are, not copied (ValueError when they are
        not the runs of ``symbols``); without them they are built here as
        ``suffix.build_key_index`` stores them. The run starts are the running sum of the run
        lengths (``walk.run_starts``, which also counts the keyframes of each value:
        ``counts``).
        """
        from index.suffix import LEN_CAP, run_lengths, text_dtype

        symbols = np.asarray(symbols)
        offsets = np.asarray(offsets, dtype=np.int64)
        n = len(symbols)
        m = len(offsets) - 1
        if text is None:
            run_syms, starts, mro = run_lengths(symbols, offsets)
            run_offsets = mro + np.arange(m + 1, dtype=np.int64)
            dt = text_dtype(size)
            text = np.full(len(run_syms) + m, np.iinfo(dt).max, dtype=dt)
            keep = np.ones(len(text), dtype=bool)
            keep[run_offsets[1:] - 1] = False
            text[keep] = run_syms
            run_len = np.zeros(len(text), dtype=np.uint8)
            run_len[keep] = np.minimum(np.diff(np.r_[starts, n]), LEN_CAP)
        T = len(text)
        if (run_offsets is None or run_len is None or len(run_offsets) != m + 1 or len(run_len) != T
                or text.dtype != text_dtype(size)):
            raise ValueError(f"a run text of {text.dtype} [{T}] with run offsets and lengths for "
                             f"{m} motions is needed, wanted {text_dtype(size)}")
        start = huge_empty(T + 1, np.int32 if n < np.iinfo(np.int32).max else np.int64)
        counts = np.zeros(size, dtype=np.int64)
        bad = run_starts(text, run_len, symbols, offsets, start, counts)
        if bad >= 0:
            raise ValueError(f"the run lengths of motion {bad} do not add up to its keyframes")
        return cls(text, start, np.asarray(run_offsets), offsets, symbols, np.asarray(times, dtype=np.float64),
                   size, counts, **kw)


#: arrays of at least this many bytes are backed by 2 MB pages where the system allows it
HUGE_MIN_BYTES = 1 << 20


def huge_empty(n: int, dtype) -> np.ndarray:
    """``np.empty(n, dtype)``, backed by transparent huge pages (2 MB) when it is large
    (``HUGE_MIN_BYTES``) and the system grants them: an anonymous map asked for them
    (``madvise``), the array 2 MB-aligned in it. The chain kernels read the run starts
    (~12 MB a 350 h key) at random places, and with 4 KB pages nearly every such read also
    misses the address translation cache (~10% of a gap atom's joined walk). Elsewhere, or
    when refused, an ordinary array (the same values either way)."""
    dtype = np.dtype(dtype)
    nbytes = n * dtype.itemsize
    advise = getattr(mmap, "MADV_HUGEPAGE", None)
    if nbytes < HUGE_MIN_BYTES or advise is None:
        return np.empty(n, dtype=dtype)
    try:
        m = mmap.mmap(-1, nbytes + (2 << 20), flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        m.madvise(advise)
    except (OSError, ValueError, AttributeError):
        return np.empty(n, dtype=dtype)
    buf = np.frombuffer(m, dtype=np.uint8)  # (holds the map: freed with the array)
    skip = -buf.ctypes.data % (2 << 20)
    return buf[skip:skip + nbytes].view(dtype)


@dataclass
class ChainMatches:
    """Every match of a chain atom in the motions asked for, as arrays of one row per match,
    sorted by motion and start. start/end: keyframes within the motion (end inclusive).
    elements: ``(path, starts, ends)`` per reported element (-1 where a gap element is
    empty); labels, refs: ``(label, starts, ends)``."""

    motion: np.ndarray
    start: np.ndarray
    end: np.ndarray
    score: np.ndarray
    elements: list
    labels: list
    refs: list
    #: optional (starts, ends) int64 ``[len(elements), n]`` whose rows are ``elements``' arrays,
    #: in order (a page gathers every element in two steps)
    grid: tuple | None = None


def _walk_piece(piece: Piece, ra: RunArrays, p, r):
    """Walk a whole piece from starts ``p`` (runs ``r``; compiled, ``walk.walk_rows``).
    Returns (indices of the rows that match, their end keyframe, their end run, per element
    (start, taken, dev) of those rows)."""
    luts, mins, maxs, centers = piece.kernel
    alive, end, end_r, starts, taken, dev = walk_rows(ra.sym, ra.start, luts, mins, maxs, centers,
                                                      np.asarray(p, dtype=np.int64), np.asarray(r, dtype=np.int64))
    return alive, end, end_r, [(starts[k], taken[k], dev[k]) for k in range(len(mins))]


def _anchored_starts(piece: Piece, ra: RunArrays, mask: np.ndarray, nruns: int) -> np.ndarray | None:
    """The stretch starts of ``piece``'s unbounded first element from which the piece can
    match, found from the suffix index: None when the candidate motions have fewer runs than
    the anchor (use those), an empty array when the piece cannot match.

    After an unbounded run of S, the next element starts with a value outside S (rule 2), so
    the run pair (S, next set - S) marks the end of every stretch a match takes. Any such
    boundary ``j`` of the piece is an anchor as long as the elements before it are unbounded
    runs whose consecutive sets are disjoint: walking back from the anchor, each stretch then
    ends exactly where the previous element's set begins. The rarest boundary is used; the
    rest of the piece is walked forward from it first (most anchors fail there), and only the
    survivors are walked back to their start.
    """
    if ra.deep is not None:
        got = deep.anchored_starts(piece, ra, mask, nruns)
        if got is not None:
            return got
    els = piece.elements
    e0 = els[0]
    last = ra.sym.shape[0] - 1
    if len(els) == 1:
        boundaries = [(0, (e0.symbols,))]
    else:
        boundaries = []
        for j in range(len(els) - 1):
            if j and not (els[j].unbounded and not (els[j - 1].symbols & els[j].symbols)):
                break
            nxt = els[j + 1].symbols - els[j].symbols
            if not els[j].unbounded:
                break
            if not nxt:
                return np.zeros(0, dtype=np.int64)  # the next element can never start
            boundaries.append((j, (els[j].symbols, frozenset(nxt))))
    counts = [ra.anchor_count(f) for _, f in boundaries]
    k = int(np.argmin(counts))
    if counts[k] > nruns:
        return None
    j, factor = boundaries[k]
    luts, mins, maxs, _ = piece.kernel
    cand = ra.anchors(factor, mask)
    if len(cand) > 4096:
        # suffix order is random text order: sorted, the walk's reads of the run arrays go
        # forward through memory (half the time at 350 h, sort included)
        cand = np.sort(cand)
    # many anchors: most fail on the rest of the piece, checked before walking back; few: they
    # mostly match, and the piece's own walk (``_PieceMatches``) is the check
    cur = anchor_walk(cand, ra.sym, ra.start, luts, mins, maxs, j, len(cand) >= ANCHOR_FORWARD_MIN)
    return sorted_unique(cur, last + 1)


#: candidate motions' runs from which a piece's starts are found from suffix-index anchors;
#: below, one compiled pass over the runs (``walk.set_runs``) costs less than the trie walks
#: that count the anchors (a few of them per piece, each reading the suffix array at random)
ANCHOR_MIN_RUNS = 4096


def _motion_mask(ra: RunArrays, motions: np.ndarray) -> np.ndarray:
    """bool ``[M]``: True at ``motions``."""
    mask = np.zeros(len(ra.offsets) - 1, dtype=bool)
    mask[motions] = True
    return mask


def _candidate_runs(ra: RunArrays, motions: np.ndarray) -> int:
    """Run positions of ``motions`` (sorted, distinct; separators left out)."""
    n = len(motions)
    if n == len(ra.run_offsets) - 1:  # every motion (a small key's whole scan)
        return len(ra.sym) - n
    return int((ra.run_offsets[motions + 1] - ra.run_offsets[motions]).sum()) - n


#: a chain of one piece whose run factor occurs at most this often in the key is started
#: from those occurrences (``starts_from_index``) instead of from the candidate motions' runs
FROM_INDEX_MAX = 1 << 15


def starts_from_index(spec: ChainSpec, ra: RunArrays) -> bool:
    """Whether ``match_chain(spec, ra, None)`` (every motion) starts ``spec`` from the
    suffix index's occurrences of its pieces' run factors: every piece is made of single
    values (``Piece.run_factor``), the run arrays have ``occurrences``, each factor occurs at
    most ``FROM_INDEX_MAX`` times, and a chain of several pieces is plain (``walk.plain_chain``
    takes the later pieces' occurrences, ``joined_starts``). Then no candidate motions are
    needed: the occurrences are where a match can start, found with one trie walk per piece,
    the motions holding every piece are those of the occurrences, and nothing else is
    scanned."""
    if ra.occurrences is None or (len(spec.pieces) > 1 and not spec.plain):
        return False
    for p in spec.pieces:
        f = p.run_factor
        if f is None:
            # one piece of sets: from its deep anchors (``deep.starts_from_index``), if few
            return len(spec.pieces) == 1 and ra.deep is not None and deep.starts_from_index(spec, ra)
        if ra.anchor_count(f) > FROM_INDEX_MAX:
            return False
    return True


def joined_starts(spec: ChainSpec, ra: RunArrays) -> tuple:
    """For a plain chain of several pieces started from the index (``starts_from_index``):
    (the first piece's starts (keyframes, runs, motions, as ``piece_starts``), the later
    pieces' runs where each can start (their factors' occurrences, sorted per piece, one int64
    array), and the bounds of each piece's share of it (``walk.plain_chain``'s ``occ``/``ob``:
    piece ``i``'s at ``ob[i]:ob[i + 1]``, empty for the first)), all cut to the motions that
    hold every piece (``joined_keys``)."""
    key, occ, ob = joined_keys(spec, ra)
    return (*_keyed_starts(spec.pieces[0], ra, key, True, spec.before, True), occ.astype(np.int64), ob)


def joined_keys(spec: ChainSpec, ra: RunArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``joined_starts``' lists with the first piece's occurrences as they are listed:
    (its sorted ``run << 32 | motion`` keys, occ (int32), ob). A match needs every piece, so
    no occurrence in a motion without all of them is ever reached.

    Each piece's occurrences are listed in the motions that hold the pieces listed before it,
    rarest factor first (``RunArrays.anchor_count``, memoised with the trie ranges), so the
    last list's motions are those holding every piece; the earlier lists are then cut to
    them and only what survives is sorted (a later piece's runs as int32: twice as fast). One
    compiled call where the run arrays have ``joined_rows`` (``suffix.joined_rows``)."""
    pieces = spec.pieces
    if ra.joined_rows is not None and len(pieces) < 255:
        key, occ, ob = ra.joined_rows([p.run_factor for p in pieces], [p.run_bounds for p in pieces])
        key.sort()  # (run order, and so motion order)
        for i in range(1, len(pieces)):
            occ[ob[i]:ob[i + 1]].sort()
        return key, occ, ob
    order = sorted(range(len(pieces)), key=lambda i: ra.anchor_count(pieces[i].run_factor))
    n_m = len(ra.offsets) - 1
    keys: list = [None] * len(pieces)
    mask = None
    for i in order:
        mark = np.zeros(n_m, dtype=bool)
        keys[i] = _listed(ra, pieces[i], mask, mark, True)
        mask = mark
        if not len(keys[i]):
            break
    last = order[-1]
    ob = np.zeros(len(pieces) + 1, dtype=np.int64)
    if any(k is None or not len(k) for k in keys):  # some piece occurs in none of the others' motions
        return _NO_RUNS, _NO_RUNS.astype(np.int32), ob
    parts = []
    for i in range(1, len(pieces)):
        runs = (keys[i] >> 32).astype(np.int32) if i == last else marked_runs(keys[i], mask)
        runs.sort()
        parts.append(runs)
    occ = parts[0] if len(parts) == 1 else np.concatenate(parts)
    ob[2:] = list(itertools.accumulate(len(x) for x in parts))
    key = keys[0] if last == 0 else marked_keys(keys[0], mask)
    key.sort()  # (run order, and so motion order)
    return key, occ, ob


def _keyed_starts(piece: Piece, ra: RunArrays, key: np.ndarray, first: bool, before: int,
                  is_sorted: bool = False) -> tuple:
    """``piece_starts``' (keyframes, runs, motions) from the ``run << 32 | motion`` keys of its
    run factor's occurrences (``_listed``), sorted here unless ``is_sorted``."""
    if not is_sorted:
        key.sort()  # (run order, and so motion order)
    pos, runs, mo = split_keys(key, ra.start, ra.sym, _NO_LUT)
    if piece.elements[0].unbounded:
        return pos, runs, mo
    pos, runs, mo = run_keyframes(ra.start, runs, mo, *piece.lead_span)
    if first and before:
        keep = pos - ra.offsets[mo] >= before
        pos, runs, mo = pos[keep], runs[keep], mo[keep]
    return pos, runs, mo


def piece_starts(piece: Piece, ra: RunArrays, motions: np.ndarray | None, mask: np.ndarray | None, first: bool,
                 before: int, nruns: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate starts of ``piece`` in ``motions`` (``mask``: bool ``[M]`` of the same, or
    None: made here if the anchors need it; ``motions`` None: every motion, or those of
    ``mask`` when given, from the suffix index's occurrences of ``piece.run_factor``, which
    must not be None),
    sorted: (keyframes, their runs, their motions). For an unbounded first element these are
    the starts of its set's stretches (the piece matches alike from every later place of the
    stretch), else every keyframe of the set. (The motions come with ``walk.set_runs``' pass
    over the candidate motions' runs; only anchors' are searched, ``RunArrays.motion_of``.)
    nruns: ``_candidate_runs(ra, motions)`` when the caller has it."""
    e0 = piece.elements[0]
    # (the run factor only where it can be used: a small scan never needs it)
    f = piece.run_factor if motions is None or nruns is None or nruns > ANCHOR_MIN_RUNS else None
    if motions is None and f is None and ra.deep is not None and deep.descends(piece):
        return deep.piece_starts_everywhere(piece, ra)  # (a piece of sets: ``starts_from_index``)
    if motions is None and (f is None or ra.occurrences is None):
        raise ValueError("a piece is started in every motion only from its run factor's occurrences "
                         "or its deep anchors (chain.starts_from_index)")
    if motions is not None and nruns is None:
        nruns = _candidate_runs(ra, motions)
    if f is not None and ra.occurrences is not None and (
            motions is None or (nruns > ANCHOR_MIN_RUNS and ra.anchor_count(f) <= nruns)):
        # single values: the piece starts in the first run of an occurrence of its run
        # factor, which the suffix index lists with its motion (in every motion:
        # ``starts_from_index``); every other start fails the walk, so these are the starts
        # below restricted to where a match can be
        # (with run bounds, only occurrences whose stored run lengths can hold the piece)
        if motions is not None and mask is None:
            mask = _motion_mask(ra, motions)  # (else: in the motions of ``mask``, ``joined_starts``)
        return _keyed_starts(piece, ra, _listed(ra, piece, mask, None, True), first, before)
    runs = None
    if ra.anchors is not None and e0.unbounded and nruns > ANCHOR_MIN_RUNS:
        runs = _anchored_starts(piece, ra, _motion_mask(ra, motions) if mask is None else mask, nruns)
        if runs is not None and not len(runs):
            return runs, runs, runs
        if runs is not None:
            mo = ra.motion_of(runs)
    if runs is None:
        # the candidate motions' runs of the set, in one compiled pass (``walk.set_runs``):
        # stretch starts, or every keyframe of the set's runs when the first element is bounded
        pos, runs, mo = set_runs(ra.run_offsets, ra.sym, ra.start, e0.lut, np.ascontiguousarray(motions, dtype=np.int64),
                                 e0.unbounded)
        if first and before and not e0.unbounded:
            keep = pos - ra.offsets[mo] >= before
            pos, runs, mo = pos[keep], runs[keep], mo[keep]
        return pos, runs, mo
    # anchors: stretch starts of an unbounded first element (the walk finds where each
    # interval of starts ends, ``_PieceMatches``)
    return ra.run_start(runs), runs, mo


def _listed(ra: RunArrays, piece: Piece, mask: np.ndarray | None, mark: np.ndarray | None,
            packed: bool) -> np.ndarray:
    """``piece``'s run factor's occurrences in the motions of ``mask`` (None: every motion),
    with its run bounds, as int64 ``run << 32 | motion`` (``packed``) or runs, in suffix order;
    their motions set in ``mark`` when given (``RunArrays.occurrence_rows``)."""
    if ra.occurrence_rows is not None:
        return ra.occurrence_rows(piece.run_factor, mask, piece.run_bounds, mark, packed)
    runs, mo = ra.occurrences(piece.run_factor, mask, piece.run_bounds)
    if mark is not None:
        mark[mo] = True
    runs = runs.astype(np.int64)
    return (runs << 32) | mo if packed else runs


class _PieceMatches:
    """The regex-level matches of one piece: intervals ``[lo, hi]`` of starts (sorted,
    disjoint) with one end each. ``parts`` hold each element's walk from the stretch's start,
    which is ``lo`` unless the atom needs keyframes before its first piece (then ``lo`` is
    later and the first element's span is cut when the match is placed)."""

    def __init__(self, piece: Piece, ra: RunArrays, lo: np.ndarray, r: np.ndarray, motion: np.ndarray,
                 before: int = 0):
        self.piece = piece
        alive, end, _, parts = _walk_piece(piece, ra, lo, r)
        lo = lo[alive]
        motion = motion[alive]
        mend = ra.offsets[motion + 1]
        e0 = piece.elements[0]
        hi = lo.copy()
        eff = lo
        if e0.unbounded and len(lo):
            hi = lo + parts[0][1] - e0.min  # >= lo: a matching row took at least min
            if before:
                eff = np.maximum(lo, ra.offsets[motion] + before)
        if before:
            keep = np.flatnonzero(hi >= eff)
            eff, hi, end, mend, motion = eff[keep], hi[keep], end[keep], mend[keep], motion[keep]
            parts = [(s[keep], t[keep], d[keep]) for s, t, d in parts]
        self.lo, self.hi, self.end, self.mend, self.motion, self.parts = eff, hi, end, mend, motion, parts

    def next_at(self, p: np.ndarray, mend: np.ndarray):
        """For each place ``p``: the index of the first match at or after it in the same
        motion (-1: none) and the start it is at."""
        j = np.searchsorted(self.hi, p, side="left")
        valid = j < len(self.hi)
        jj = np.where(valid, j, 0)
        q = np.maximum(self.lo[jj] if len(self.lo) else p, p)
        valid &= q < mend
        return np.where(valid, jj, -1), q


#: anchors from which ``anchor_walk`` checks the rest of the piece before walking back
ANCHOR_FORWARD_MIN = 16384

#: first-piece starts walked at once (bounds the memory of one step: ~40 arrays of this size)
BLOCK_STARTS = 1 << 18


def match_chain(spec: ChainSpec, ra: RunArrays, motions: np.ndarray, key: str = "",
                local_labels: frozenset = frozenset(), *, deadline: float | None = None,
                max_matches: int | None = None) -> ChainMatches:
    """Every match of the chain ``spec`` in ``motions`` (sorted int64 ids; None: in every
    motion, when ``starts_from_index(spec, ra)``).

    The first piece's starts are walked in blocks of whole motions; ``deadline``
    (``time.monotonic()``) and ``max_matches`` are checked between blocks
    (``QueryTimeout`` / ``QueryLimitError``).
    """
    if motions is not None:
        motions = np.asarray(motions, dtype=np.int64)

    def check_time():
        if deadline is not None and time.monotonic() > deadline:
            raise QueryTimeout(f"query ran past its time budget matching key {key!r}")

    check_time()
    # (with few runs to walk, an impossible chain is found as fast by walking them)
    nruns = None if motions is None else _candidate_runs(ra, motions)
    if nruns is not None and nruns <= ANCHOR_MIN_RUNS and len(spec.pieces) == 1 and spec.plain and \
            spec.pieces[0].elements[0].unbounded:
        # one plain piece over few runs (a small key's every motion): its stretch starts and
        # its walk in one compiled call (``walk.scan_single_piece``: set_runs, single_piece)
        out = _match_plain(spec.pieces[0], ra, None, None, motions)
        check_time()
        return out
    joined = None
    if nruns is not None and ra.anchor_count is not None and nruns > ANCHOR_MIN_RUNS and _impossible(spec, ra):
        lo = runs = m_of = np.zeros(0, dtype=np.int64)
    else:
        if motions is None and len(spec.pieces) > 1:
            if spec.whole_runs is not None:
                # every element one run of one value: matched from the occurrences alone
                out = _match_runs_chain(spec, ra, *joined_keys(spec, ra))
                check_time()
                return out
            lo, runs, m_of, *joined = joined_starts(spec, ra)
        else:
            lo, runs, m_of = piece_starts(spec.pieces[0], ra, motions, None, True, spec.before, nruns)
    if len(lo) <= BLOCK_STARTS:
        out = _match_block(spec, ra, lo, runs, m_of, local_labels, joined)
        check_time()
        return out
    parts: list[ChainMatches] = []
    total = 0
    i = 0
    while i < len(lo):
        j = min(i + BLOCK_STARTS, len(lo))
        if j < len(lo):  # end the block at a motion boundary
            j = int(np.searchsorted(m_of, m_of[j - 1], side="right"))
        check_time()
        part = _match_block(spec, ra, lo[i:j], runs[i:j], m_of[i:j], local_labels, joined)
        parts.append(part)
        total += len(part.motion)
        if max_matches is not None and total > max_matches:
            raise QueryLimitError(f"query matches more than {max_matches} sub-clips; make it more specific")
        i = j
    cat = np.concatenate
    return ChainMatches(cat([p.motion for p in parts]), cat([p.start for p in parts]), cat([p.end for p in parts]),
                        cat([p.score for p in parts]),
                        [(x[0], cat([p.elements[k][1] for p in parts]), cat([p.elements[k][2] for p in parts]))
                         for k, x in enumerate(parts[0].elements)],
                        [(x[0], cat([p.labels[k][1] for p in parts]), cat([p.labels[k][2] for p in parts]))
                         for k, x in enumerate(parts[0].labels)],
                        [(x[0], cat([p.refs[k][1] for p in parts]), cat([p.refs[k][2] for p in parts]))
                         for k, x in enumerate(parts[0].refs)])


def _match_block(spec: ChainSpec, ra: RunArrays, lo: np.ndarray, runs: np.ndarray, motion: np.ndarray,
                 local_labels: frozenset, joined: list | None = None) -> ChainMatches:
    """``match_chain`` for the first-piece starts ``lo`` in ``runs`` of ``motion`` (whole
    motions); ``joined``: the later pieces' starts of a plain chain, ``joined_starts``' last
    two."""
    pieces = spec.pieces
    if spec.plain:
        if len(pieces) == 1:
            return _match_plain(pieces[0], ra, lo, runs, motion)
        return _match_plain_chain(spec, ra, lo, runs, motion, joined)
    n_m = len(ra.offsets) - 1
    pm = [_PieceMatches(pieces[0], ra, lo, runs, motion, spec.before)]
    first = pm[0]
    rows = np.arange(len(first.lo))
    # chain the later pieces from each first-piece interval (same for every start in it)
    end = first.end.copy()
    mend = first.mend
    ok = np.ones(len(rows), dtype=bool)
    placed = [(first.lo, rows)]  # per piece: its start per row, index into its matches
    for i in range(1, len(pieces)):
        alive = np.flatnonzero(ok)
        ms = first.motion[alive]  # sorted
        ms = ms[np.r_[True, ms[1:] != ms[:-1]]] if len(ms) else ms
        mk = np.zeros(n_m, dtype=bool)
        mk[ms] = True
        pmi = _PieceMatches(pieces[i], ra, *piece_starts(pieces[i], ra, ms, mk, False, 0))
        pm.append(pmi)
        j, q = pmi.next_at(end + pieces[i].gap_min, mend)
        ok &= j >= 0
        jj = np.maximum(j, 0)
        end = np.where(ok, pmi.end[jj] if len(pmi.end) else end, end)
        placed.append((q, jj))
    if spec.after:  # the open end's minimum, after the last piece's final place
        ok &= mend - end >= spec.after
    # rows: first-piece intervals whose chain succeeded (regex level), the others dropped
    # now; then constraints
    start, row_motion, hi = first.lo, first.motion, first.hi
    whole = bool(ok.all())  # (then piece 0's parts are its rows as they are)
    if not whole:
        sel = np.flatnonzero(ok)
        start, row_motion, hi, end = start[sel], row_motion[sel], hi[sel], end[sel]
        placed = [(q[sel], jj[sel]) for q, jj in placed]
        ok = ok[sel]
    mstart = ra.offsets[row_motion]
    # element spans per row: (path, s, e_exclusive), tolerance deviations in element order
    spans, devs = [], []
    gaps_kf = np.zeros(len(start), dtype=np.int64)
    gap_spans = []
    placed_end = start  # (set at the end of each piece, read by the next)
    for i, piece in enumerate(pieces):
        q, jj = placed[i]
        pmi = pm[i]
        if i > 0:
            prev_end = placed_end
            gaps_kf = gaps_kf + (q - prev_end)
            gap_spans.append((piece.gap_path, prev_end, q))
        for k, el in enumerate(piece.elements):
            if i == 0 and whole:
                s, taken, dev = pmi.parts[k]
            elif len(pmi.lo):
                s, taken, dev = (x[jj] for x in pmi.parts[k])
            else:
                s = taken = dev = np.zeros(len(q), dtype=np.int64)
            if k == 0:
                # the interval's start may be later than where the walk was made: the first
                # element then takes fewer keyframes (its end is the same)
                shift = q - s
                s = q
                w = np.flatnonzero((shift > 0) & ok)
                if el.tol is not None and len(w):
                    dev = dev.copy()
                    dev[w] = _tol_dev(ra, el, q[w], s[w] + taken[w] - shift[w])
                taken = taken - shift
            spans.append((el, s, s + taken))
            if el.tol is not None:
                devs.append(dev / el.tol[1])
        placed_end = spans[-1][2]
    spans = [(el, x.copy(), e) if i == 0 else (el, x, e) for i, (el, x, e) in enumerate(spans)]
    all_rows = np.arange(len(start))
    ok &= _constraints(spans, all_rows, row_motion, mstart, ra, local_labels)
    keep = np.flatnonzero(ok)
    start = start.copy()
    # leftmost, non-overlapping (rule 1): a match whose interval begins inside the previous
    # match starts where that one ended, if its interval reaches that far
    m_of = row_motion[keep]
    if len(keep) > 1:
        same = m_of[1:] == m_of[:-1]
        clash = same & (start[keep][1:] < end[keep][:-1])
        if np.any(clash) and not _first_constrained(spans, local_labels):
            # compiled: the first element's span may shrink without changing acceptance
            take, q = greedy_rows(m_of, start[keep], end[keep], hi[keep])
            moved = take & (q != start[keep])
            mv, qm = keep[moved], q[moved]
            if len(mv):
                el0, s0, e0 = spans[0]
                start[mv] = qm
                s0[mv] = qm
                if el0.tol is not None:
                    devs[0][mv] = _tol_dev(ra, el0, qm, e0[mv]) / el0.tol[1]
            keep = keep[take]
            m_of = row_motion[keep]
        elif np.any(clash):
            bad = np.zeros(n_m, dtype=bool)
            bad[m_of[1:][clash]] = True
            keep = _greedy(keep, m_of, bad[m_of], start, end, hi,
                           spans, devs, row_motion, mstart, ra, local_labels)
            m_of = row_motion[keep]
    st, en = start[keep], end[keep]
    ms = mstart[keep]
    length = en - st
    penalty = GAP_WEIGHT * gaps_kf[keep]
    tol_total = np.zeros(len(keep), dtype=np.float64)
    for d in devs:
        tol_total = tol_total + d[keep]
    penalty = penalty + TOLERANCE_WEIGHT * tol_total + 0.0
    score = np.maximum(0.0, 1.0 - penalty / length)
    elements = []
    gi = 0
    for i, piece in enumerate(pieces):
        if i > 0:
            path, a, b = gap_spans[i - 1]
            if path is not None:
                a, b = a[keep], b[keep]
                empty = b <= a
                elements.append((path, np.where(empty, -1, a - ms), np.where(empty, -1, b - 1 - ms)))
        for el in piece.elements:
            _, s, e = spans[gi]
            gi += 1
            if el.path is not None:
                elements.append((el.path, s[keep] - ms, e[keep] - 1 - ms))
    labels, refs = [], []
    for el, s, e in spans:
        if el.label is not None:
            labels.append((el.label, s[keep] - ms, e[keep] - 1 - ms))
        for c in el.at:
            if isinstance(c, ast.AtLabel) and c.label not in local_labels:
                refs.append((c.label, s[keep] - ms, e[keep] - 1 - ms))
    return ChainMatches(m_of, st - ms, en - 1 - ms, score, elements, labels, refs)



def _match_plain(piece: Piece, ra: RunArrays, lo: np.ndarray | None, runs: np.ndarray | None,
                 motion: np.ndarray) -> ChainMatches:
    """``_match_block`` of a chain that is one piece with no labels, constraints or open-end
    minimums: the walk, rule 1, the scores and the element spans in one compiled pass
    (``walk.single_piece``; its rows, scores and spans are ``_match_block``'s). ``lo`` None:
    the piece's stretch starts found in the runs of the motions ``motion`` in the same call
    (``walk.scan_single_piece``; an unbounded first element)."""
    luts, mins, maxs, centers = piece.kernel
    if lo is None:  # (``motion``: the motions whose runs to start in, ``walk.scan_single_piece``)
        m, st, en, score, es, ee = scan_single_piece(ra.run_offsets, ra.sym, ra.start, ra.symbols, ra.offsets, luts,
                                                     mins, maxs, centers, piece.tol_eps,
                                                     np.ascontiguousarray(motion, dtype=np.int64), GAP_WEIGHT,
                                                     TOLERANCE_WEIGHT)
    else:
        m, st, en, score, es, ee = single_piece(ra.sym, ra.start, ra.symbols, ra.offsets, luts, mins, maxs, centers,
                                                piece.tol_eps, np.asarray(lo, dtype=np.int64),
                                                np.asarray(runs, dtype=np.int64), np.asarray(motion, dtype=np.int64),
                                                GAP_WEIGHT, TOLERANCE_WEIGHT)
    elements = [(el.path, es[k], ee[k]) for k, el in enumerate(piece.elements) if el.path is not None]
    return ChainMatches(m, st, en, score, elements, [], [], (es, ee) if len(elements) == len(es) else None)


def _match_runs_chain(spec: ChainSpec, ra: RunArrays, key: np.ndarray, occ: np.ndarray,
                      ob: np.ndarray) -> ChainMatches:
    """``_match_plain_chain`` of a chain whose every element is one whole run of one value
    (``ChainSpec.whole_runs``), from its pieces' occurrences (``joined_keys``): the same rows,
    scores and spans, in one compiled pass that reads only run starts (``walk.runs_chain``)."""
    *_, gap_min = spec.chain_kernel
    m, st, en, score, es, ee, gs, ge = runs_chain(ra.start, ra.offsets, key, spec.whole_runs, occ, ob, gap_min,
                                                  GAP_WEIGHT)
    return ChainMatches(m, st, en, score, _chain_elements(spec, es, ee, gs, ge), [], [])


def _chain_elements(spec: ChainSpec, es, ee, gs, ge) -> list:
    """The reported ``(path, starts, ends)`` of a plain chain's rows: each gap before its piece,
    then the piece's elements (``walk.plain_chain``'s ``[E, k]`` and ``[P - 1, k]`` spans)."""
    elements = []
    k = 0
    for i, piece in enumerate(spec.pieces):
        if i and piece.gap_path is not None:
            elements.append((piece.gap_path, gs[i - 1], ge[i - 1]))
        for el in piece.elements:
            if el.path is not None:
                elements.append((el.path, es[k], ee[k]))
            k += 1
    return elements


def _match_plain_chain(spec: ChainSpec, ra: RunArrays, lo: np.ndarray, runs: np.ndarray,
                       motion: np.ndarray, joined: list | None = None) -> ChainMatches:
    """``_match_block`` of a plain chain of several pieces (``ChainSpec.plain``): the pieces
    placed, rule 1, the scores and the element and gap spans in one compiled pass
    (``walk.plain_chain``; the same rows, scores and spans as ``_match_block``'s passes).
    ``joined``: (runs, bounds) where the later pieces can start (``joined_starts``), else
    the walk steps through the runs after each piece."""
    luts, mins, maxs, centers, eps, bounds, gap_min = spec.chain_kernel
    occ, ob = joined if joined is not None else (_NO_RUNS, _NO_RUNS)
    m, st, en, score, es, ee, gs, ge = plain_chain(
        ra.sym, ra.start, ra.symbols, ra.offsets, luts, mins, maxs, centers, eps, bounds, gap_min, occ, ob,
        np.asarray(lo, dtype=np.int64), np.asarray(runs, dtype=np.int64), np.asarray(motion, dtype=np.int64),
        GAP_WEIGHT, TOLERANCE_WEIGHT)
    return ChainMatches(m, st, en, score, _chain_elements(spec, es, ee, gs, ge), [], [])


#: ``walk.split_keys``' "not walked back"
_NO_LUT = np.zeros(0, dtype=bool)

#: ``walk.plain_chain``'s ``occ``/``ob`` when the later pieces are searched run by run (writable,
#: as the arrays ``joined_starts`` makes: one compiled signature)
_NO_RUNS = np.zeros(0, dtype=np.int64)


def _impossible(spec: ChainSpec, ra: RunArrays) -> bool:
    """True when some boundary of the chain occurs nowhere in the key: after an unbounded
    repetition of S the next element starts with a value outside S (rule 2), so the runs
    (S, next set - S) must follow each other somewhere (one suffix-index count each)."""
    for piece in spec.pieces:
        els = piece.elements
        for a, b in zip(els, els[1:]):
            if a.unbounded and ra.anchor_count((a.symbols, frozenset(b.symbols - a.symbols))) == 0:
                return True
    return False


def _constraints(spans: list, rows: np.ndarray, row_motion, mstart, ra: RunArrays, local_labels) -> np.ndarray:
    """Rule 6 on rows ``rows``: every element's ``@`` constraints hold (bool per row)."""
    ok = np.ones(len(rows), dtype=bool)
    rm, m0 = row_motion[rows], mstart[rows]
    for el, s, e in spans:
        if not el.at:
            continue
        s, e = s[rows], e[rows]
        for c in el.at:
            if isinstance(c, ast.AtTime):
                x = _time_index(ra, rm, c.seconds)
                ok &= (s - m0 <= x) & (x < e - m0)
            elif isinstance(c, ast.AtKeyframe):
                ok &= (s - m0 <= c.index) & (c.index < e - m0)
            elif c.label in local_labels:
                other = [(s2[rows], e2[rows]) for el2, s2, e2 in spans if el2.label == c.label]
                if not other:
                    ok &= False
                else:
                    s2, e2 = other[0]
                    ok &= (s < e2) & (s2 < e)
    return ok


def _first_constrained(spans: list, local_labels) -> bool:
    """True when the first element's span takes part in a constraint (its own ``@``, or a
    label of it that an ``@$label`` of this atom checks): then moving a match's start changes
    whether it is accepted, and ``_greedy`` checks again row by row."""
    el0 = spans[0][0]
    if el0.at:
        return True
    return el0.label is not None and el0.label in local_labels and any(
        isinstance(c, ast.AtLabel) and c.label == el0.label for el, _, _ in spans for c in el.at)


def _greedy(keep, m_of, clashing, start, end, hi, spans, devs, row_motion, mstart, ra, local_labels):
    """Rule 1 in the motions where an accepted match begins inside the previous one
    (``clashing``: per kept row). Row by row within each motion (all such motions at once):
    a row whose interval ``[start, hi]`` lies before the last taken end is skipped; one that
    reaches past it starts there (the first element's span shrinks: its constraints are
    checked again and its tolerance measured again) and is taken if they still hold.
    ``start``, the first element's span and its deviation are updated in place."""
    rows = keep[clashing]
    motions = m_of[clashing]
    firsts = np.r_[0, np.flatnonzero(motions[1:] != motions[:-1]) + 1]
    rank = np.arange(len(rows)) - np.repeat(firsts, np.diff(np.r_[firsts, len(rows)]))
    slot = np.repeat(np.arange(len(firsts)), np.diff(np.r_[firsts, len(rows)]))
    prev_end = np.full(len(firsts), -1, dtype=np.int64)
    taken = np.zeros(len(rows), dtype=bool)
    el0, s0, e0 = spans[0]
    tol_i = 0 if el0.tol is not None else None
    for k in range(int(rank.max()) + 1):
        sel = np.flatnonzero(rank == k)
        r, sl = rows[sel], slot[sel]
        pe = prev_end[sl]
        fresh = start[r] >= pe
        moved = ~fresh & (hi[r] >= pe)
        take = fresh.copy()
        if np.any(moved):
            mv = r[moved]
            q = pe[moved]
            start[mv] = q
            s0[mv] = q
            if tol_i is not None:
                devs[tol_i][mv] = _tol_dev(ra, el0, q, e0[mv]) / el0.tol[1]
            take[moved] = _constraints(spans, mv, row_motion, mstart, ra, local_labels)
        taken[sel] = take
        prev_end[sl[take]] = end[r[take]]
    out = np.concatenate([keep[~clashing], rows[taken]])
    out.sort()
    return out

def _tol_dev(ra: RunArrays, el: Element, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sum of |symbol - center| over keyframes [a, b) per row."""
    n = b - a
    idx = np.repeat(a - np.cumsum(n) + n, n) + np.arange(int(n.sum()), dtype=np.int64)
    d = np.abs(ra.symbols[idx].astype(np.int64) - el.tol[0])
    out = np.zeros(len(a), dtype=np.int64)
    nz = np.flatnonzero(n > 0)
    if len(nz):
        out[nz] = np.add.reduceat(d, (np.cumsum(n) - n)[nz])
    return out


def _time_index(ra: RunArrays, motions: np.ndarray, seconds: float) -> np.ndarray:
    """Per row: the keyframe (within its motion) covering ``seconds``: the last at or before."""
    out = np.empty(len(motions), dtype=np.int64)
    for m in sorted(set(motions.tolist())):
        k = (m, seconds)
        x = ra._time_cache.get(k)
        if x is None:
            a, b = ra.offsets[m], ra.offsets[m + 1]
            x = ra._time_cache[k] = int(np.searchsorted(ra.times[a:b], seconds + 1e-9, side="right")) - 1
        out[motions == m] = x
    return out

"""Necessary factors of an atom's pattern: what the index may use to narrow candidates.

A *factor* is a tuple of symbol sets ``(S0, S1, ...)``; it is *necessary* for a pattern when
every match of the pattern contains keyframes ``i, i+1, ...`` whose symbols lie in
``S0, S1, ...``. The index keeps only motions that contain every factor, so a factor that is
not necessary silently loses results; the property test in tests/test_query_match.py checks
necessity on random patterns and sequences.

Derivation (a small algebra over the pattern tree, sound because possessive/atomic matching
only ever *removes* matches of the plain regular language): for each node we know an exact
per-position description when its length is fixed, a prefix every match begins with, a
suffix every match ends with, and factors found inside. Concatenation joins the left suffix
to the right prefix; ``x{m,n}`` with m >= 1 keeps x's prefix/suffix and, for m >= 2, the
junction between copies; alternation unions position-wise (a match of ``a|b`` contains a
factor of ``a`` or one of ``b``, so it contains their position-wise union).
"""
from __future__ import annotations

import math
from typing import NamedTuple

from index.query import ast

MAX_FACTOR_LEN = 24
MAX_FACTORS = 4

Factor = tuple  # tuple[frozenset[int], ...]


class _Info(NamedTuple):
    """What is known of a node's matches (a tuple: a query makes dozens, and a frozen
    dataclass takes several times as long to make)."""

    fixed: Factor | None  # exact per-position sets when every match has this length
    prefix: Factor
    suffix: Factor
    factors: tuple  # of Factor
    min_len: int


def _leaf(s: frozenset) -> _Info:
    return _Info((s,), (s,), (s,), (), 1)


def _mk(fixed, prefix, suffix, factors, min_len) -> _Info:
    """An ``_Info`` with its parts cut to ``MAX_FACTOR_LEN``; ``factors`` holds no empty
    factor (callers add only non-empty ones: the factors of an ``_Info`` never are)."""
    if fixed is not None and len(fixed) > MAX_FACTOR_LEN:
        fixed = None
    return _Info(fixed, tuple(prefix[:MAX_FACTOR_LEN]), tuple(suffix[-MAX_FACTOR_LEN:]) if suffix else (),
                 factors, min_len)


_EMPTY = _Info((), (), (), (), 0)
_NOTHING = _Info(None, (), (), (), 0)  # may match the empty sequence; nothing is necessary


def _concat(a: _Info, b: _Info) -> _Info:
    fixed = a.fixed + b.fixed if a.fixed is not None and b.fixed is not None else None
    prefix = a.fixed + b.prefix if a.fixed is not None else a.prefix
    suffix = a.suffix + b.fixed if b.fixed is not None else b.suffix
    junction = (a.suffix + b.prefix)
    if len(junction) > MAX_FACTOR_LEN:
        junction = junction[max(0, len(a.suffix) - MAX_FACTOR_LEN // 2):][:MAX_FACTOR_LEN]
    return _mk(fixed, prefix, suffix, a.factors + b.factors + ((junction,) if junction else ()), a.min_len + b.min_len)


def _union(fs: list) -> Factor:
    n = min(len(f) for f in fs)
    return tuple(frozenset().union(*(f[i] for f in fs)) for i in range(n))


def _union_suffix(fs: list) -> Factor:
    n = min(len(f) for f in fs)
    if n == 0:
        return ()
    return tuple(frozenset().union(*(f[len(f) - n + i] for f in fs)) for i in range(n))


def _alt(infos: list, size: int) -> _Info:
    fixed = None
    if all(i.fixed is not None for i in infos) and len({len(i.fixed) for i in infos}) == 1:
        fixed = _union([i.fixed for i in infos])
    prefix = _union([i.prefix for i in infos])
    suffix = _union_suffix([i.suffix for i in infos])
    cands = [_ranked([*i.factors, i.prefix, i.suffix] + ([i.fixed] if i.fixed else []), size) for i in infos]
    factors: tuple = ()
    if all(cands):
        factors = tuple(f for f in (_union([c[j] for c in cands]) for j in range(min(len(c) for c in cands))) if f)
    return _mk(fixed, prefix, suffix, factors, min(i.min_len for i in infos))


def _repeat(x: _Info, lo: int, hi: int | None) -> _Info:
    if hi == 0:
        return _EMPTY
    if lo == 0:
        return _NOTHING
    if x.fixed is not None and hi == lo:
        junction = x.suffix + x.prefix
        return _mk(x.fixed * lo if len(x.fixed) * lo <= MAX_FACTOR_LEN else None,
                   (x.fixed * min(lo, MAX_FACTOR_LEN))[:MAX_FACTOR_LEN],
                   (x.fixed * min(lo, MAX_FACTOR_LEN))[-MAX_FACTOR_LEN:],
                   x.factors + (junction,) if lo >= 2 and junction else x.factors, x.min_len * lo)
    prefix = (x.fixed * min(lo, MAX_FACTOR_LEN)) if x.fixed is not None else x.prefix
    suffix = (x.fixed * min(lo, MAX_FACTOR_LEN)) if x.fixed is not None else x.suffix
    junction = (x.suffix + x.prefix)[:MAX_FACTOR_LEN]
    extra = (junction,) if lo >= 2 and junction else ()
    return _mk(None, prefix, suffix[-MAX_FACTOR_LEN:], x.factors + extra, x.min_len * lo)


_LEAF_TYPES = frozenset((ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any))


def info(p: object, sets: dict, size: int) -> _Info:
    """Factor information of pattern node ``p``; ``sets`` maps single-keyframe nodes (by id)
    to their symbol sets."""
    t = type(p)
    if t in _LEAF_TYPES:
        return _leaf(sets[id(p)])
    if t is ast.Repeat:
        return _repeat(info(p.item, sets, size), p.min, p.max)
    if t is ast.Seq:
        out = _EMPTY
        for it in p.items:
            out = _concat(out, _leaf(sets[id(it)]) if type(it) in _LEAF_TYPES else info(it, sets, size))
        return out
    if t is ast.Tagged:
        return info(p.item, sets, size)
    if t is ast.Alt:
        return _alt([info(o, sets, size) for o in p.options], size)
    raise TypeError(p)


def _cost(f: Factor, size: int) -> float:
    """Log of the fraction of random strings that contain ``f`` at a given place: lower is
    more selective."""
    return sum(math.log(max(len(s), 1) / size) for s in f)


def _split_full(f: Factor, size: int) -> list:
    """Split at positions that allow every symbol (they filter nothing)."""
    out, cur = [], []
    for s in f:
        if len(s) >= size:
            if cur:
                out.append(tuple(cur))
            cur = []
        else:
            cur.append(s)
    if cur:
        out.append(tuple(cur))
    return out


class _Logs(dict):
    """symbol set -> ``_cost``'s term for it, worked out on first look-up."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def __missing__(self, s: frozenset) -> float:
        out = self[s] = math.log(max(len(s), 1) / self.size)
        return out


def _ranked(fs: list, size: int) -> list:
    """The factors ``fs`` cut at their full positions (``_split_full``), each once, most
    selective first (``_cost``, then longer; ties in the order first seen). A query's
    candidates repeat (a prefix is often the suffix and the fixed part) and share their sets,
    so each candidate is cut once and each set's log is taken once."""
    logs = _Logs(size)
    cost = logs.__getitem__
    tried, seen, out, keys = set(), set(), [], []
    for f in fs:
        f = tuple(f)
        if not f or f in tried:
            continue
        tried.add(f)
        for g in (_split_full(f, size) if max(map(len, f)) >= size else (f,)):
            if g not in seen:
                seen.add(g)
                out.append(g)
                keys.append((sum(map(cost, g)), -len(g)))  # ``_cost``'s terms, summed in the same order
    order = sorted(range(len(out)), key=keys.__getitem__)
    return [out[k] for k in order]


def necessary_factors(core: object, sets: dict, size: int) -> tuple:
    """Up to ``MAX_FACTORS`` necessary factors of ``core``, most selective first."""
    if type(core) is ast.Seq and len(core.items) <= MAX_FACTOR_LEN:
        shape = _flat_shape(core.items)
        if shape == "values":
            # single keyframes one after the other: the candidates are the sequence's
            # prefixes and the sequence itself, which is the most selective (when every set
            # allows some symbol less than all, each adds a negative cost) and holds them all
            whole = tuple(sets[id(x)] for x in core.items)
            if max(map(len, whole)) < size:
                return (whole,)
        elif shape == "runs":
            # runs ``S+`` one after the other: what ``info`` finds is the first set, every
            # two consecutive sets, and the first and last set (prefix and suffix)
            ss = [sets[id(_untagged(x).item)] for x in core.items]
            return _select([(ss[0],), *zip(ss, ss[1:]), (ss[0],), (ss[-1],)], size)
    i = info(core, sets, size)
    return _select([*i.factors, i.prefix, i.suffix] + ([i.fixed] if i.fixed else []), size)


def _untagged(p):
    while type(p) is ast.Tagged:
        p = p.item
    return p


def _flat_shape(items: tuple) -> str | None:
    """"values" when every item is a single-keyframe node, "runs" when every item is a
    (maybe tagged) repetition ``x{1,n}`` (n > 1 or unbounded) of one, else None."""
    if all(type(x) in _LEAF_TYPES for x in items):
        return "values"
    for x in items:
        x = _untagged(x)
        if not (type(x) is ast.Repeat and type(x.item) in _LEAF_TYPES and x.min == 1 and x.max != 1):
            return None
    return "runs"


def _select(cands: list, size: int) -> tuple:
    """The ranked candidates (``_ranked``) but those a kept one contains, up to ``MAX_FACTORS``."""
    kept: list = []
    for f in _ranked(cands, size):
        for k in kept:
            if _contains(k, f):
                break
        else:
            kept.append(f)
            if len(kept) == MAX_FACTORS:
                break
    return tuple(kept)


def _contains(big: Factor, small: Factor) -> bool:
    """True when every occurrence of ``big`` holds an occurrence of ``small``."""
    m = len(small)
    for o in range(len(big) - m + 1):
        for j in range(m):
            if not big[o + j] <= small[j]:
                break
        else:
            return True
    return False

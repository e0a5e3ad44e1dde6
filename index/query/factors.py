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


def info(p: object, sets: dict, size: int) -> _Info:
    """Factor information of pattern node ``p``; ``sets`` maps single-keyframe nodes (by id)
    to their symbol sets."""
    if isinstance(p, (ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any)):
        return _leaf(sets[id(p)])
    if isinstance(p, ast.Tagged):
        return info(p.item, sets, size)
    if isinstance(p, ast.Seq):
        out = _EMPTY
        for it in p.items:
            out = _concat(out, info(it, sets, size))
        return out
    if isinstance(p, ast.Alt):
        return _alt([info(o, sets, size) for o in p.options], size)
    if isinstance(p, ast.Repeat):
        return _repeat(info(p.item, sets, size), p.min, p.max)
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


def _ranked(fs: list, size: int) -> list:
    seen, out = set(), []
    for f in fs:
        for g in _split_full(tuple(f), size):
            if g not in seen:
                seen.add(g)
                out.append(g)
    out.sort(key=lambda g: (_cost(g, size), -len(g)))
    return out


def necessary_factors(core: object, sets: dict, size: int) -> tuple:
    """Up to ``MAX_FACTORS`` necessary factors of ``core``, most selective first."""
    i = info(core, sets, size)
    cands = [*i.factors, i.prefix, i.suffix] + ([i.fixed] if i.fixed else [])
    ranked = _ranked(cands, size)
    # drop factors contained in a kept one (a kept factor implies them)
    kept: list = []
    for f in ranked:
        if not any(_contains(k, f) for k in kept):
            kept.append(f)
        if len(kept) == MAX_FACTORS:
            break
    return tuple(kept)


def _contains(big: Factor, small: Factor) -> bool:
    """True when every occurrence of ``big`` holds an occurrence of ``small``."""
    n, m = len(big), len(small)
    return any(all(big[o + j] <= small[j] for j in range(m)) for o in range(n - m + 1))

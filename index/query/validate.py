"""Check a (simplified) tree against an index's alphabets and the engine's limits.

Every failure is one clear error: ``UnknownKeyError`` with the nearest key names,
``QueryValueError`` for values outside a key's alphabet (names on categorical keys, integer
symbols on numeric keys) and for misused labels, ``QueryLimitError`` for queries too large.
Also resolves value nodes to symbol sets (``symbol_set``), used by ``compile``.
"""
from __future__ import annotations

import difflib
from typing import NamedTuple

from keys.alphabet import Alphabet

from index.query import ast
from index.query.errors import QueryLimitError, QueryValueError, UnknownKeyError

MAX_ATOMS = 16
MAX_PATTERN_NODES = 400
MAX_REPEAT = 1000
MAX_EDITS = 5
MAX_LABELS = 32
MAX_UNBOUNDED_GAPS = 12
#: symbols the value sets of a query may name in all (a full alphabet per ``_``, ``..`` range
#: or ``[^ ]`` set counted whole): every set is built, and each chain's tables set symbol by
#: symbol, before a query's time budget is first checked
MAX_SET_SYMBOLS = 1 << 20


def symbol_set(node: object, alphabet: Alphabet, key: str) -> frozenset[int]:
    """The symbols one keyframe may have to match ``node`` (a Value, Range, Tolerance, Set
    or Any). Raises ``QueryValueError`` for values outside the alphabet."""
    size = alphabet.size
    if isinstance(node, ast.Any):
        return frozenset(range(size))
    if isinstance(node, ast.Value):
        return frozenset((_symbol(node.value, alphabet, key),))
    if isinstance(node, ast.Range):
        _numeric(alphabet, key, f"{node.lo}..{node.hi}")
        for v in (node.lo, node.hi):
            _in_range(v, alphabet, key)
        return frozenset(range(node.lo, node.hi + 1))
    if isinstance(node, ast.Tolerance):
        _numeric(alphabet, key, f"({node.center}~{node.eps})")
        _in_range(node.center, alphabet, key)
        if node.eps < 0 or node.eps > MAX_REPEAT:
            raise QueryValueError(f"{key}: tolerance ({node.center}~{node.eps}) must be between 0 and {MAX_REPEAT}")
        return frozenset(range(max(0, node.center - node.eps), min(size - 1, node.center + node.eps) + 1))
    if isinstance(node, ast.Set):
        out: frozenset[int] = frozenset()
        named = 0
        for it in node.items:
            one = symbol_set(it, alphabet, key)
            named += len(one)
            if named > MAX_SET_SYMBOLS:  # (``[0..9999 0..9999 ...]``: each range is built)
                _too_many_symbols(key, named)
            out |= one
        return frozenset(range(size)) - out if node.negated else out
    raise TypeError(f"not a single-keyframe node: {node!r}")


def _symbol(v: str | int, alphabet: Alphabet, key: str) -> int:
    if alphabet.names is not None:
        if isinstance(v, int) or (isinstance(v, str) and v not in alphabet.names):
            names = list(alphabet.names)
            folded = {n.lower(): n for n in names}
            near = [folded[x] for x in difflib.get_close_matches(str(v).lower(), list(folded), n=3, cutoff=0.5)]
            hint = f"; did you mean {', '.join(near)}?" if near else ""
            raise QueryValueError(f"{key} is categorical: {v!r} is not one of {' '.join(names)}{hint}")
        return alphabet.names.index(v)
    if not isinstance(v, int):
        raise QueryValueError(
            f"{key} is numeric (symbols 0..{alphabet.size - 1}, value = {alphabet.min:g} + symbol * {alphabet.inc:g}): "
            f"write an integer symbol, not {v!r}"
        )
    _in_range(v, alphabet, key)
    return v


def _numeric(alphabet: Alphabet, key: str, what: str) -> None:
    if alphabet.names is not None:
        raise QueryValueError(f"{key} is categorical ({' '.join(alphabet.names)}): {what} needs a numeric key")


def _in_range(v: int, alphabet: Alphabet, key: str) -> None:
    if not 0 <= v < alphabet.size:
        raise QueryValueError(f"{key}: value {v} is outside its alphabet (symbols 0..{alphabet.size - 1})")


def check_key(key: str, alphabets: dict[str, Alphabet]) -> Alphabet:
    """The alphabet of ``key``, or ``UnknownKeyError`` naming the nearest known keys."""
    if key in alphabets:
        return alphabets[key]
    names = sorted(alphabets)
    near = difflib.get_close_matches(key, names, n=3, cutoff=0.5)
    if not near:  # 'right_hand' should find 'disp.right_hand'
        near = [n for n in names if key.lower() in n.lower()][:3]
    raise UnknownKeyError(key, near, len(names))


class AtomFacts(NamedTuple):
    """What ``validate`` learnt of one atom on its walk, for ``compile`` (which would walk the
    pattern again for each): ``sets`` maps every single-keyframe node of the pattern, by
    ``id``, to its symbol set; ``labels``: the labels (``$name``) the pattern defines."""

    sets: dict
    labels: frozenset
    atom: ast.Atom  # the atom (``ast.atoms`` order)


def validate(query: ast.Query, alphabets: dict[str, Alphabet], facts: list | None = None) -> None:
    """Raise the first problem of ``query`` (see module docstring); return None if fine.

    facts: if given, filled with one ``AtomFacts`` per atom, in ``ast.atoms`` order."""
    atoms = [query.expr] if type(query.expr) is ast.Atom else ast.atoms(query)
    if len(atoms) > MAX_ATOMS:
        raise QueryLimitError(f"query has {len(atoms)} atomic queries; the limit is {MAX_ATOMS}")
    if query.within is not None and not (0 <= query.within <= 3600):
        raise QueryValueError(f"WITHIN {query.within}s must be between 0 and 3600 seconds")
    defined: dict[str, int] = {}
    referenced: set[str] = set()
    named = [0]  # symbols of the query's sets so far (MAX_SET_SYMBOLS)
    for ai, atom in enumerate(atoms):
        alphabet = alphabets[atom.key] if atom.key in alphabets else check_key(atom.key, alphabets)
        if not 0 <= atom.edits <= MAX_EDITS:
            raise QueryLimitError(f"{atom.key}: ~{atom.edits} edits; the limit is {MAX_EDITS}")
        found = _walk(atom, alphabet, defined, referenced, ai, named)
        if facts is not None:
            facts.append(found)
    if type(query.expr) is not ast.Atom:  # (one atom has no NOT)
        _check_not_labels(query.expr, False)
    if referenced:
        missing = sorted(referenced - set(defined))
        if missing:
            raise QueryValueError(f"label ${missing[0]} is referenced (@${missing[0]}) but never defined "
                                  f"(write ${missing[0]} after an element)")
    if len(defined) > MAX_LABELS:
        raise QueryLimitError(f"query defines {len(defined)} labels; the limit is {MAX_LABELS}")


_LEAVES = (ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any)
_LEAF_TYPES = frozenset(_LEAVES)
_NO_LABELS: frozenset = frozenset()


def _flat_sets(items: tuple, alphabet: Alphabet) -> dict | None:
    """The symbol sets of a pattern that is a sequence of values and tolerances or runs of
    them (``still+ moving+ still+``, ``(3~1)+ (5~1)+``: the atoms perform writes), by ``id``,
    when every one is valid; None for anything else (``_walk`` then checks the pattern node by
    node, raising its first problem). No labels, gaps or limits to check: at most 199 items of
    two nodes each, repetition bounds within ``MAX_REPEAT``."""
    if len(items) > (MAX_PATTERN_NODES - 1) // 2:
        return None
    size, names = alphabet.size, alphabet.names
    sets: dict[int, frozenset] = {}
    for it in items:
        t = type(it)
        if t is ast.Repeat:
            if it.min > MAX_REPEAT or (it.max is not None and it.max > MAX_REPEAT):
                return None
            it = it.item
            t = type(it)
        if t is ast.Value:
            v = it.value
            if names is None and type(v) is int and 0 <= v < size:
                sets[id(it)] = frozenset((v,))
            elif names is not None and type(v) is str and v in names:
                sets[id(it)] = frozenset((names.index(v),))
            else:
                return None
        elif t is ast.Tolerance and names is None and 0 <= it.center < size and 0 <= it.eps <= MAX_REPEAT:
            sets[id(it)] = frozenset(range(max(0, it.center - it.eps), min(size - 1, it.center + it.eps) + 1))
        else:
            return None
    return sets


def _walk(atom: ast.Atom, alphabet: Alphabet, defined: dict, referenced: set, ai: int, named: list) -> AtomFacts:
    """Check every node of ``atom``'s pattern in pre-order (the first problem met is the one
    raised) and resolve its single-keyframe nodes; one loop over a stack, dispatching on the
    node's type (the commonest nodes, values and runs of them, first). A flat sequence of
    valid values and runs of them takes ``_flat_sets`` (the same sets, nothing to raise:
    at most 199 sets of 2,001 symbols). ``named``: ``[n]``, the symbols of the query's sets
    before this atom, counted on (``MAX_SET_SYMBOLS``; a set's size is known before it is
    built only for ranges, so the count is checked as each set is made)."""
    if type(atom.pattern) is ast.Seq:
        flat = _flat_sets(atom.pattern.items, alphabet)
        if flat is not None:
            return AtomFacts(flat, _NO_LABELS, atom)
    key = atom.key
    size = alphabet.size
    names = alphabet.names
    sets: dict[int, frozenset] = {}
    labels: set[str] = set()
    nodes = gaps = 0
    stack = [(atom.pattern, False)]
    pop, push = stack.pop, stack.append
    while stack:
        p, repeated = pop()
        nodes += 1
        if nodes > MAX_PATTERN_NODES:
            raise QueryLimitError(f"{key}: pattern has more than {MAX_PATTERN_NODES} elements")
        t = type(p)
        if t in _LEAF_TYPES:
            i = id(p)
            if i in sets:  # a node the query uses twice (``parse`` shares equal elements)
                named[0] += len(sets[i])  # (each use is a chain element with its own table)
                if named[0] > MAX_SET_SYMBOLS:
                    _too_many_symbols(key, named[0])
                continue
            if t is ast.Value:
                v = p.value
                # the common values inline; anything else (and every error) through ``symbol_set``
                if names is None and type(v) is int and 0 <= v < size:
                    sets[i] = frozenset((v,))
                elif names is not None and type(v) is str and v in names:
                    sets[i] = frozenset((names.index(v),))
                else:
                    sets[i] = symbol_set(p, alphabet, key)
            elif t is ast.Tolerance and names is None and 0 <= p.center < size and 0 <= p.eps <= MAX_REPEAT:
                sets[i] = frozenset(range(max(0, p.center - p.eps), min(size - 1, p.center + p.eps) + 1))
            else:
                if t is ast.Range and type(p.lo) is int and type(p.hi) is int and p.hi - p.lo >= MAX_SET_SYMBOLS:
                    _too_many_symbols(key, named[0] + p.hi - p.lo + 1)
                sets[i] = symbol_set(p, alphabet, key)
            named[0] += len(sets[i])
            if named[0] > MAX_SET_SYMBOLS:
                _too_many_symbols(key, named[0])
        elif t is ast.Repeat:
            top = p.max if p.max is not None else p.min
            if top > MAX_REPEAT:
                raise QueryLimitError(f"{key}: repetition bound {top} is above the limit {MAX_REPEAT}")
            if p.max is None and isinstance(p.item, ast.Any):
                gaps += 1
                if gaps > MAX_UNBOUNDED_GAPS:
                    raise QueryLimitError(f"{key}: more than {MAX_UNBOUNDED_GAPS} unbounded gaps")
            push((p.item, True))
        elif t is ast.Seq or t is ast.Alt:
            kids = p.items if t is ast.Seq else p.options
            for i in range(len(kids) - 1, -1, -1):
                push((kids[i], repeated))
        elif t is ast.Tagged:
            if repeated:
                raise QueryValueError(
                    f"{key}: labels and @ constraints cannot be used inside a repeated group "
                    "(a repeated element has no single span); tag the whole repetition instead"
                )
            if p.label is not None:
                if p.label in defined:
                    raise QueryValueError(f"label ${p.label} is defined twice")
                defined[p.label] = ai
                labels.add(p.label)
            for c in p.at:
                if isinstance(c, ast.AtLabel):
                    referenced.add(c.label)
                elif isinstance(c, ast.AtTime) and not (0 <= c.seconds < 1e7):
                    raise QueryValueError(f"{key}: @{c.seconds}s is not a time in a clip")
                elif isinstance(c, ast.AtKeyframe) and not (0 <= c.index < 10**9):
                    raise QueryValueError(f"{key}: @#{c.index} is not a keyframe index")
            push((p.item, repeated))
        elif isinstance(p, _LEAVES):  # (a subclass of a leaf)
            sets[id(p)] = symbol_set(p, alphabet, key)
            named[0] += len(sets[id(p)])
            if named[0] > MAX_SET_SYMBOLS:
                _too_many_symbols(key, named[0])
        else:
            raise QueryValueError(f"{key}: not a pattern element: {p!r}")
    return AtomFacts(sets, frozenset(labels), atom)


def _too_many_symbols(key: str, n: int) -> None:
    raise QueryLimitError(f"{key}: the query's value sets name {n} symbols or more in all (each _ or [^ ] "
                          f"counts its whole alphabet); the limit is {MAX_SET_SYMBOLS}")


def _check_not_labels(e, under_not: bool) -> None:
    """Labels are bound by matches; a match under NOT is never part of a result, so a label
    defined there could never be referenced."""
    if isinstance(e, ast.Atom):
        if under_not and _defines_label(e.pattern):
            raise QueryValueError(f"{e.key}: labels ($name) cannot be defined under NOT")
    elif isinstance(e, ast.Not):
        _check_not_labels(e.arg, True)
    elif isinstance(e, (ast.And, ast.Or)):
        for a in e.args:
            _check_not_labels(a, under_not)


def _defines_label(p) -> bool:
    if isinstance(p, ast.Tagged) and p.label is not None:
        return True
    return any(_defines_label(c) for c in ast.children(p))

"""Pattern tree -> regular-expression text, one character per keyframe (``chr(symbol)``).

Dialects: ``"regex"`` — the matching rules of docs/query-language.md: repetitions of
anything but ``_`` possessive, gaps lazy, an unbounded gap and what follows it up to the
next one atomic (valid for Python's ``re`` (3.11+) and the ``regex`` package alike);
``"fuzzy"`` — plain greedy repetitions and no atomic groups, for ``~k`` atoms, because the
``regex`` package's fuzzy matcher misses matches through possessive quantifiers; ``"re2"``
— the nearest google-re2 text (a benchmark baseline; no capture groups).

``Emitter`` also records the capture groups the matcher needs to report elements, count gap
keyframes, measure tolerance and check labels and time constraints.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from index.query import ast


@dataclass
class Group:
    """A capture group: its number and what it is for."""

    number: int
    path: str | None = None  # report as an element (a top-level element's tree path)
    gap: bool = False  # its keyframes count as gap keyframes
    tol: tuple | None = None  # (center, eps): measure the distance of its keyframes to center
    label: str | None = None
    at: tuple = ()  # temporal constraints (ast.AtTime | AtKeyframe | AtLabel)


def encode(symbols: np.ndarray, size: int) -> str:
    """A key sequence as text, one character (``chr(symbol)``) per keyframe."""
    s = np.asarray(symbols)
    if size <= 256:
        return s.astype(np.uint8).tobytes().decode("latin-1")
    return s.astype("<u4").tobytes().decode("utf-32-le")


def _char(c: int, dialect: str) -> str:
    if dialect == "re2":
        return f"\\x{{{c:x}}}"
    return f"\\x{c:02x}" if c < 256 else f"\\u{c:04x}"


def char_class(symbols: frozenset, dialect: str = "regex") -> str:
    """A character class for a set of symbols (consecutive symbols merged into ranges)."""
    if not symbols:
        return "[^\\x{0}-\\x{10ffff}]" if dialect == "re2" else "(?!)"
    xs = sorted(symbols)
    if len(xs) == 1:
        return _char(xs[0], dialect)  # one symbol: a bare escape parses faster than a class
    parts, lo = [], xs[0]
    for a, b in zip(xs, xs[1:] + [None]):
        if b is None or b != a + 1:
            parts.append(_char(lo, dialect) if lo == a else f"{_char(lo, dialect)}-{_char(a, dialect)}")
            lo = b
    return "[" + "".join(parts) + "]"


_LEAVES = (ast.Value, ast.Range, ast.Set, ast.Tolerance)


def is_gap(p: object) -> bool:
    """``_`` or a repetition of ``_``."""
    return isinstance(p, ast.Any) or (isinstance(p, ast.Repeat) and isinstance(p.item, ast.Any))


def unbounded_gap(p: object) -> bool:
    """``_*``, ``_+``, ``_{m,}``."""
    return isinstance(p, ast.Repeat) and isinstance(p.item, ast.Any) and p.max is None


def split_at_gaps(items: list) -> tuple[list[list], list[tuple[int, str | None]]]:
    """A core's top-level ``(path, node)`` items cut at its unbounded gaps into *pieces*
    (rule 3): (the pieces' items, per piece the gap before it as (minimum keyframes, the
    gap's path); the first piece's is (0, None)). Consecutive gaps merge into one, so a
    bounded gap next to an unbounded one joins it."""
    chunks: list[list] = [[]]
    gaps: list[tuple[int, str | None]] = [(0, None)]
    prev_gap = False
    for path, it in items:
        if unbounded_gap(it) or (prev_gap and is_gap(it)):
            if prev_gap:
                gaps[-1] = (gaps[-1][0] + min_len(it), gaps[-1][1])
            else:
                chunks.append([])
                gaps.append((min_len(it), path))
            prev_gap = True
            continue
        prev_gap = False
        chunks[-1].append((path, it))
    return chunks, gaps


def min_len(p: object) -> int:
    """The fewest keyframes ``p`` can match."""
    if isinstance(p, (ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any)):
        return 1
    if isinstance(p, ast.Tagged):
        return min_len(p.item)
    if isinstance(p, ast.Seq):
        return sum(min_len(i) for i in p.items)
    if isinstance(p, ast.Alt):
        return min(min_len(o) for o in p.options)
    if isinstance(p, ast.Repeat):
        return p.min * min_len(p.item)
    raise TypeError(p)


def _choices(p: object) -> int | None:
    """How many ways the ``"regex"`` dialect can backtrack through ``p`` at one place, or
    None when that is unbounded or grows with the sequence (a choice inside a repetition,
    an unbounded gap inside a group)."""
    if isinstance(p, (ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any)):
        return 1
    if isinstance(p, ast.Tagged):
        return _choices(p.item)
    if isinstance(p, ast.Repeat):
        if isinstance(p.item, ast.Any):
            return None if p.max is None else p.max - p.min + 1
        return 1 if _choices(p.item) == 1 else None  # possessive, unless it must backtrack inside
    parts = [_choices(c) for c in ast.children(p)]
    if any(c is None for c in parts):
        return None
    out = sum(parts) if isinstance(p, ast.Alt) else int(np.prod(parts, dtype=np.float64))
    return out


def safe_for_re(items: list, budget: int = 10_000) -> bool:
    """True when a piece cannot backtrack more than ``budget`` ways per start, so Python's
    ``re`` (fast, but without a timeout) may scan it; else the ``regex`` package (with a
    timeout) does."""
    total = 1.0
    for it in items:
        c = _choices(it)
        if c is None:
            return False
        total *= c
    return total <= budget


class Emitter:
    """Builds regex text for pattern nodes; ``groups`` collects the capture groups made.

    sets: symbol set of every single-keyframe node, by ``id(node)``.
    """

    def __init__(self, sets: dict[int, frozenset]):
        self.sets = sets
        self.groups: list[Group] = []

    def _open(self, record: bool, **kw) -> tuple[str, str]:
        if not record:
            return "(?:", ")"
        self.groups.append(Group(len(self.groups) + 1, **kw))
        return "(", ")"

    def emit(self, p, path: str, top: bool, dialect: str, record: bool = True, repeated: bool = False) -> str:
        """Text for node ``p`` at tree path ``path``. ``top``: report it as an element;
        ``record``: make capture groups; ``repeated``: inside a repetition."""
        rec = record and dialect != "re2"
        want: dict = dict(path=path if (top and not repeated and path) else None)
        if isinstance(p, ast.Tagged):
            want.update(label=p.label, at=p.at)
            o, c = self._open(rec, **want)
            return o + self.emit(p.item, path, False, dialect, record, repeated) + c
        if is_gap(p):
            o, c = self._open(rec, gap=True, **want)
            return o + self._gap(p) + c
        # a leaf is one character (class): no group around it unless one is recorded
        if isinstance(p, ast.Tolerance):
            if not rec:
                return char_class(self.sets[id(p)], dialect)
            o, c = self._open(rec, tol=(p.center, p.eps), **want)
            return o + char_class(self.sets[id(p)], dialect) + c
        if isinstance(p, (ast.Value, ast.Range, ast.Set)):
            if not (rec and want["path"] is not None):
                return char_class(self.sets[id(p)], dialect)
            o, c = self._open(rec and want["path"] is not None, **want)
            return o + char_class(self.sets[id(p)], dialect) + c
        if isinstance(p, ast.Repeat) and isinstance(p.item, ast.Tolerance):
            # one group for the whole run of a tolerance, measured in one slice
            o, c = self._open(rec, tol=(p.item.center, p.item.eps), **want)
            return o + char_class(self.sets[id(p.item)], dialect) + self._quant(p, dialect) + c
        o, c = self._open(rec and want["path"] is not None, **want)
        child = (lambda i: f"{path}.{i}") if path else str
        if isinstance(p, ast.Seq):
            return o + self._seq(p, path, dialect, record, repeated) + c
        if isinstance(p, ast.Alt):
            opts = [self.emit(x, child(i), False, dialect, record, repeated) for i, x in enumerate(p.options)]
            return o + "(?:" + "|".join(opts) + ")" + c
        if isinstance(p, ast.Repeat):
            groups = len(self.groups)
            inner = self.emit(p.item, child(0), False, dialect, record, True)
            if isinstance(p.item, _LEAVES) and len(self.groups) == groups and not inner.startswith("("):
                return o + inner + self._quant(p, dialect) + c  # one character (class), quantified
            return o + "(?:" + inner + ")" + self._quant(p, dialect) + c
        raise TypeError(p)

    @staticmethod
    def _quant(p: ast.Repeat, dialect: str) -> str:
        q = {(1, None): "+", (0, None): "*", (0, 1): "?"}.get((p.min, p.max))
        if q is None:
            q = f"{{{p.min}}}" if p.max == p.min else f"{{{p.min},{'' if p.max is None else p.max}}}"
        return q + ("+" if dialect == "regex" else "")

    @staticmethod
    def _gap(p) -> str:
        if isinstance(p, ast.Any):
            return "."
        if p.max == p.min:
            return f".{{{p.min}}}"
        if (p.min, p.max) == (0, None):
            return ".*?"
        if (p.min, p.max) == (1, None):
            return ".+?"
        return f".{{{p.min},{'' if p.max is None else p.max}}}?"

    def _seq(self, p: ast.Seq, path: str, dialect: str, record: bool, repeated: bool) -> str:
        parts: list[str] = []
        atomic = False
        for i, it in enumerate(p.items):
            sub = self.emit(it, f"{path}.{i}" if path else str(i), False, dialect, record, repeated)
            if unbounded_gap(it) and dialect == "regex":
                # the gap and what follows it: earliest place, never revisited
                parts.append(")(?>" if atomic else "(?>")
                atomic = True
            parts.append(sub)
        if atomic:
            parts.append(")")
        return "".join(parts)


_CHAIN_LEAVES = frozenset((ast.Value, ast.Range, ast.Set, ast.Tolerance))


def chain_piece_texts(chunk: list, sets: dict, top: bool) -> tuple[str, str, list] | None:
    """For a piece whose elements are chain elements (a value set or a repetition of one,
    maybe tagged once), in one loop: (``Emitter(sets).emit(node, path, top, "regex")``
    joined over the piece's ``(path, node)`` items, the same with ``top=False,
    record=False`` joined, the emitter's groups); None for any other piece (the Emitter's
    walk then makes them; tests/test_compile_fast.py holds the two equal)."""
    groups: list[Group] = []
    cap: list[str] = []
    bare: list[str] = []
    for path, it in chunk:
        tag = None
        node = it
        if type(node) is ast.Tagged:
            tag, node = node, node.item
        t = type(node)
        if t is ast.Repeat:
            leaf = node.item
            lt = type(leaf)
            if lt not in _CHAIN_LEAVES:
                return None
            run = char_class(sets[id(leaf)]) + Emitter._quant(node, "regex")
            if lt is not ast.Tolerance and run.startswith("("):  # "(?!)": the empty set
                run = "(?:" + run[:4] + ")" + run[4:]
            b = "(?:" + run + ")"
        elif t in _CHAIN_LEAVES:
            leaf, lt = node, t
            run = b = char_class(sets[id(node)])
        else:
            return None
        path_of = path if (top and path and tag is None) else None  # what the element reports itself
        if tag is not None:  # a group for the tag (the element's path, label, constraints), then the element's
            groups.append(Group(len(groups) + 1, path=path if (top and path) else None, label=tag.label, at=tag.at))
            b = "(?:" + b + ")"
        if lt is ast.Tolerance:  # a group measures the tolerance (of the run, or the one keyframe)
            groups.append(Group(len(groups) + 1, path=path_of, tol=(leaf.center, leaf.eps)))
            c = "(" + run + ")"
        elif path_of is not None:
            groups.append(Group(len(groups) + 1, path=path_of))
            c = "(" + run + ")"
        else:
            c = "(?:" + run + ")" if t is ast.Repeat else run
        cap.append("(" + c + ")" if tag is not None else c)
        bare.append(b)
    return "".join(cap), "".join(bare), groups

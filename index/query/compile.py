"""Compile a query tree into matchers: one ``CompiledAtomic`` per atom, and a
``CompiledQuery`` (``evaluate``) for the composite.

An atom's pattern becomes regular expressions over the motion's keyframes encoded as text,
one character per keyframe (``regexgen``). The matching rules are those of
docs/query-language.md ("Semantics of an atom"); in short: leftmost non-overlapping
matches; repetitions of anything but ``_`` possessive; gaps as short as possible, an
unbounded gap and what follows it placed at its earliest place for good; ``|`` in order;
unbounded gaps at the ends not part of the match but marking the atom open for the Eq. 19
join; time constraints filter the chosen match (a rejected match resumes the scan one
keyframe after its start).

The core of an atom is cut at its top-level unbounded gaps into *pieces*; ``find`` matches
piece after piece with memoised searches (near-linear scans), scanning with Python's ``re``
where a piece cannot backtrack much and with the ``regex`` package (which has a timeout)
elsewhere, and re-matching a found piece with capture groups only to report its elements.
``regex_text`` is one regex equivalent to the whole matcher (a property test holds them
equal).
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import regex

from keys.alphabet import Alphabet

from index.query import ast
from index.query.chain import chain_spec
from index.query.errors import QueryLimitError, QueryTimeout, QueryValueError
from index.query.factors import necessary_factors
from index.query.jsonform import from_json
from index.query.parse import parse_simplified
from index.query.regexgen import (Emitter, chain_piece_texts, encode, is_gap, min_len, safe_for_re, split_at_gaps,
                                   unbounded_gap)
from index.query.simplify import simplify
from index.query.validate import check_key, symbol_set, validate

__all__ = ["AtomMatch", "CompiledAtomic", "compile_atoms", "compile_query", "encode"]

#: seconds one scan of one motion may take when the caller gave no deadline
DEFAULT_SCAN_TIMEOUT_S = 10.0
#: score weights (docs/query-language.md, "Results and ranking")
GAP_WEIGHT = 0.5
TOLERANCE_WEIGHT = 0.5
EDIT_WEIGHT = 1.0


@dataclass(frozen=True)
class AtomMatch:
    """One match of an atom in one motion.

    start/end: keyframe indices of the first and last matched keyframe (end inclusive).
    score: in [0, 1] (1 = exact, no gaps). edits: edits used by ``~k`` matching.
    elements: ``(path, start, end)`` per reported element (top-level elements and tagged
    ones; ``path`` is the element's dotted position in the atom's pattern tree).
    labels: ``(label, start, end)`` bound by ``$label``. refs: ``(label, start, end)`` for
    ``@$label`` constraints on labels of other atoms (checked by the composite join).
    """

    start: int
    end: int
    score: float = 1.0
    edits: int = 0
    elements: tuple = ()
    labels: tuple = ()
    refs: tuple = ()


@dataclass(frozen=True)
class _Piece:
    """A gap-free stretch of an atom's top level.

    scan: compiled pattern without capture groups (``re`` or ``regex``; ``uses_regex``);
    cap: the same with capture groups (``regex``), re-matched at a found start, or None
    when ``groups`` refer to the scan match itself (``~k``) or there are none;
    whole_path: the tree path of the piece's one element, reported from its span;
    gap_min/gap_path: the unbounded gap before the piece (minimum length, tree path).
    """

    scan: object
    uses_regex: bool
    cap: object
    groups: list
    whole_path: str | None
    gap_min: int
    gap_path: str | None

    def search(self, text: str, pos: int, timeout: float):
        if self.uses_regex:
            return self.scan.search(text, pos, timeout=timeout)
        return self.scan.search(text, pos)


class _ReCapture:
    """A capture pattern compiled by ``re``, matched like a ``regex`` one (``timeout`` is
    ignored: it is only used for pieces ``safe_for_re`` found unable to backtrack much)."""

    __slots__ = ("rx",)

    def __init__(self, rx: re.Pattern):
        self.rx = rx

    def match(self, text: str, pos: int, timeout: float | None = None):
        return self.rx.match(text, pos)


class CompiledAtomic:
    """One atom, compiled. ``find`` is the plain matcher the index and the oracle share.

    key: the key name. index: the atom's position in the query (left to right).
    factors: tuple of necessary factors (tuples of frozenset[int]): every match contains
    each as a contiguous run of keyframes whose symbols lie in the sets; () = no filter.
    factor_choices: tuple of factor tuples; every match contains *all* factors of *at
    least one* choice (``(factors,)`` for exact atoms; pigeonhole parts for ``~k``;
    () = no filter). An index narrows by the union over choices of the intersection over
    each choice's factors.
    regex_text: one ``regex``-package pattern equivalent to ``find``. re2_text: the nearest
    google-re2 pattern (greedy, no lookarounds; a benchmark baseline, not the semantics),
    None for ``~k`` atoms.
    open_left/open_right: the pattern starts/ends with an unbounded gap (Eq. 19 join).
    run_factors/runs_imply_factors: the factors over runs an index's run-level suffix index
    narrows by, and whether they imply every keyframe factor (then ``factors`` is not needed).
    Everything but the key, the open ends and the chain shape is worked out on first use.
    """

    def __init__(self, atom: ast.Atom, alphabet: Alphabet, index: int, local_labels: frozenset = frozenset(),
                 known_sets: dict | None = None):
        """known_sets: the symbol set of every single-keyframe node of the pattern, by
        ``id(node)`` (``validate``'s ``AtomFacts.sets``, kept as this atom's); None: resolved here."""
        self.atom = atom
        self.key = atom.key
        self.index = index
        self.alphabet = alphabet
        self.edits = atom.edits
        self._size = alphabet.size
        self._local_labels = local_labels
        core, before, after, self.open_left, self.open_right, items = self._strip(atom.pattern)
        length, chain = _top_facts(items)
        if length == 0:
            raise QueryValueError(f"{self.key}: the pattern can match zero keyframes; give it at least one value")
        if self.edits and self.edits >= length:
            raise QueryValueError(
                f"{self.key}: ~{self.edits} edits on a pattern of {length} keyframe(s) would match anywhere"
            )
        if self.edits:
            _check_fuzzy(core, self.key)
        self._sets: dict[int, frozenset] = known_sets if known_sets is not None else self._collect_sets(atom.pattern)
        self._core = core  # (``factors`` and ``factor_choices`` are worked out on first use)
        look_b = f"(?<=.{{{before}}})" if before else ""
        look_a = f"(?=.{{{after}}})" if after else ""
        if self.edits:
            em = Emitter(self._sets)
            body = "".join(em.emit(it, path, True, "fuzzy") for path, it in items)
            self.regex_text = f"(?se){look_b}(?:{body}){{e<={self.edits}}}{look_a}"
            self._pieces = [_Piece(regex.compile(self.regex_text), True, None, em.groups, None, 0, None)]
            self._re2_args = None
            self._chain_args = None
        else:
            # the regexes' text (``_bare``, ``regex_text``) is made and the pieces' regexes
            # are compiled on first use (``_pieces``): an index matches chain atoms without them
            self._split_args = (items, look_b, look_a)
            self._re2_args = (items, look_b, look_a)
            # the chain form's arrays are built on first use (``chain``): a composite's atoms
            # with few candidates are matched by their regexes instead
            self._chain_args = (items, before, after) if chain else None
        self._after = after  # keyframes the trailing open gap needs after the match

    @cached_property
    def factors(self) -> tuple:
        """The atom's necessary factors (see the class docstring), worked out on first use:
        an index that needs none of them (``index.engine``: the run factors imply them) never
        pays for the derivation."""
        return () if self.edits else necessary_factors(self._core, self._sets, self._size)

    @cached_property
    def factor_choices(self) -> tuple:
        """See the class docstring (on first use, as ``factors``)."""
        return self._pigeonhole(self._core) if self.edits else (self.factors,)

    @cached_property
    def run_factors(self) -> tuple:
        """Necessary factors of the atom *over runs*, which the run-level suffix index can use
        and keyframe-level factors cannot express: a tuple of tuples of symbol sets, () for
        ``~k`` atoms. Worked out on first use, in one walk (tests/test_compile_fast.py holds
        it to a reference walk).

        ``BF+ RF+ LF+`` needs the runs BF, RF, LF one after the other; as keyframes it only
        implies ``BF RF`` and ``RF LF`` (the RF run may be long). In a maximal chunk of the
        pattern made of single keyframes and repetitions of one value, each element lies
        inside one run and consecutive elements in the same or the next run, which is exactly
        what ``KeySuffixIndex.ranges`` walks. Anything else (gaps, optional parts,
        alternation, a repeated set of several values) ends a chunk. Chunks of one element
        filter little and are left out. After an unbounded repetition of a set S (possessive,
        docs/query-language.md rule 2) the next element starts in a run whose value is
        outside S, so its set loses S there: ``(3~1)+ (4~1)+`` needs the runs ``{2 3 4} {5}``
        one after the other, not ``{2 3 4} {3 4 5}``."""
        if self.edits:
            return ()
        flat: list = []
        _run_walk(self.atom.pattern, self._sets, flat)
        flat.append(None)
        chunks, cur = [], []
        after = None  # the set of the possessive stretch just before, if any
        for x in flat:
            if x is None:  # a break between chunks
                if len(cur) >= 2:
                    chunks.append(tuple(cur))
                cur, after = [], None
            else:
                s, tail = x
                # the next element starts in the run after a possessive stretch: outside its set
                cur.append(s - after if after is not None else s)
                after = s if tail else None
        return tuple(chunks)

    @cached_property
    def runs_imply_factors(self) -> bool:
        """Whether the run factors imply every keyframe factor the atom can have
        (``index.engine._implied``): pieces of two or more runs ``V+`` of single values,
        consecutive values different, between unbounded gaps, so an index needs no keyframe
        factor (tests/test_query_match.py checks it on random patterns)."""
        if self.edits:
            return False
        p = self.atom.pattern
        sets = self._sets
        piece: list = []
        for it in (p.items if type(p) is ast.Seq else (p,)):
            while type(it) is ast.Tagged:
                it = it.item
            if type(it) is not ast.Repeat or it.max is not None:
                return False
            item = it.item
            while type(item) is ast.Tagged:
                item = item.item
            if type(item) is ast.Any:  # an unbounded gap ends a piece
                if len(piece) == 1:
                    return False
                piece = []
                continue
            if it.min != 1:  # ``4{2,}``: two keyframes of 4, which no run factor says
                return False
            s = sets.get(id(item))
            if s is None or len(s) != 1 or (piece and piece[-1] == s):
                return False
            piece.append(s)
        return len(piece) != 1

    @cached_property
    def chain(self):
        """The atom's ``index.query.chain.ChainSpec``, or None when it is not a chain."""
        if self._chain_args is None:
            return None
        items, before, after = self._chain_args
        return chain_spec(items, self._sets, self._size, before, after)

    @property
    def is_chain(self) -> bool:
        """``chain is not None``, without building it."""
        return self._chain_args is not None

    @cached_property
    def _pieces(self) -> list[_Piece]:
        return self._split(*self._split_args)

    @cached_property
    def _bare(self) -> dict[str, str]:
        """Each top-level element's regex text without groups (shared by the pieces and
        ``regex_text``)."""
        return {path: Emitter(self._sets).emit(it, path, False, "regex", record=False)
                for path, it in self._split_args[0]}

    @cached_property
    def regex_text(self) -> str:
        """One regex equivalent to the piecewise matcher (for baselines and tests); set
        when compiled for ``~k`` atoms."""
        return self._texts(*self._split_args)

    @cached_property
    def _fast_tol(self) -> list:
        """find_fast's tolerance groups: a group matches only values within eps of its
        center, so its deviation is the sum over d = 1..eps of d * (keyframes at center -/+ d)."""
        return [(g.number, g.tol[1], chr(g.tol[0]),
                 [(chr(g.tol[0] - d) if g.tol[0] >= d else "", chr(g.tol[0] + d), d) for d in range(1, g.tol[1] + 1)])
                for g in self._pieces[0].groups if g.tol is not None and g.tol[1] > 0]

    @cached_property
    def fast(self) -> bool:
        """One piece whose groups only report elements or measure tolerance: its matches are
        the scan's finditer, the score needs at most the tolerance groups (``find_fast``);
        several pieces: no tolerance groups either, the score is then the gaps between them."""
        return not self.edits and all(
            not g.gap and g.label is None and not g.at and (len(self._pieces) == 1 or g.tol is None)
            for pc in self._pieces for g in pc.groups)

    @cached_property
    def _time_constraints(self) -> bool:
        return any(isinstance(c, ast.AtTime) for pc in self._pieces for g in pc.groups for c in g.at)

    def explain(self) -> dict:
        """What this atom compiled to (JSON-ready): regexes, factors as value labels, pieces."""
        def label(f):
            return [[self.alphabet.label(x) for x in sorted(sset)] for sset in f]
        return {
            "atom": self.index, "key": self.key, "edits": self.edits,
            "open": [self.open_left, self.open_right],
            "regex": self.regex_text, "re2": self.re2_text,
            "factors": [label(f) for f in self.factors],
            "factor_choices": [[label(f) for f in c] for c in self.factor_choices],
            "pieces": [{"gap_min": p.gap_min, "engine": "regex" if p.uses_regex else "re"} for p in self._pieces],
        }

    # -- construction
    def _strip(self, p):
        """Split leading/trailing unbounded gaps off the pattern (see module docstring):
        (core, keyframes the gaps before / after need, open left / right, the core's top-level
        ``(path, node)`` items)."""
        if type(p) is not ast.Seq:
            if unbounded_gap(p):
                raise QueryValueError(f"{self.key}: the pattern has nothing but gaps; give it at least one value")
            return p, 0, 0, False, False, [("", p)]
        items = p.items
        if items and not (is_gap(items[0]) or is_gap(items[-1])):  # the common case: nothing to strip
            return p, 0, 0, False, False, list(zip(_PATHS, items)) if len(items) <= len(_PATHS) else \
                [(str(i), it) for i, it in enumerate(items)]

        def take(seq):
            n, mins, unbounded = 0, 0, False
            for it in seq:
                if not is_gap(it):
                    break
                n += 1
                mins += min_len(it)
                unbounded |= unbounded_gap(it)
            return (n, mins) if unbounded else (0, 0)

        nl, before = take(items)
        nr, after = take(reversed(items[nl:]))
        core = items[nl:len(items) - nr]
        if not core:
            raise QueryValueError(f"{self.key}: the pattern has nothing but gaps; give it at least one value")
        top = [(str(i), it) for i, it in enumerate(core, nl)]
        if len(core) == 1:
            return core[0], before, after, nl > 0, nr > 0, top
        return (p if len(core) == len(items) else ast.Seq(tuple(core))), before, after, nl > 0, nr > 0, top

    def _pigeonhole(self, core) -> tuple:
        """Factor choices of a ``~k`` atom: the core's top level cut into k+1 consecutive
        parts. k edits touch at most k parts, so every match holds some part exactly, hence
        all of that part's necessary factors. An alternation at the top gives the choices
        of all its options (a match is within k edits of one of them). () when a part has
        no factor (no filter)."""
        while isinstance(core, ast.Tagged):
            core = core.item
        if isinstance(core, ast.Alt):
            out: list = []
            for o in core.options:
                c = self._pigeonhole(o)
                if not c:
                    return ()
                out.extend(x for x in c if x not in out)
            return tuple(out)
        items = list(core.items) if isinstance(core, ast.Seq) else [core]
        k1 = self.edits + 1
        weights = [0 if is_gap(it) else 1 for it in items]
        if sum(weights) < k1:
            return ()
        parts, cur, seen = [], [], 0
        for it, w in zip(items, weights):
            cur.append(it)
            seen += w
            # close a part once it holds its share of the non-gap elements
            if len(parts) < k1 - 1 and seen >= (len(parts) + 1) * sum(weights) / k1:
                parts.append(cur)
                cur = []
        parts.append(cur)
        out = []
        for part in parts:
            node = part[0] if len(part) == 1 else ast.Seq(tuple(part))
            f = necessary_factors(node, self._sets, self._size) if part else ()
            if not f:
                return ()
            out.append(f)
        return tuple(out)

    def _collect_sets(self, p) -> dict[int, frozenset]:
        """The symbol set of every single-keyframe node under ``p``, by id (``_sets``), for
        an atom compiled without ``validate``'s."""
        key, sets = self.key, {}
        stack = [p]
        while stack:
            x = stack.pop()
            if isinstance(x, _LEAVES):
                sets[id(x)] = symbol_set(x, self.alphabet, key)
            elif isinstance(x, ast.Seq):
                stack.extend(x.items)
            elif isinstance(x, ast.Alt):
                stack.extend(x.options)
            elif isinstance(x, (ast.Repeat, ast.Tagged)):
                stack.append(x.item)
        return sets

    def _split(self, items: list, look_b: str, look_a: str) -> list[_Piece]:
        """The core cut at its top-level unbounded gaps into pieces matched one after the
        other (``find``); consecutive gaps merge into one (``regexgen.split_at_gaps``)."""
        chunks, gaps = split_at_gaps(items)
        pieces = []
        for i, (chunk, (gmin, gpath)) in enumerate(zip(chunks, gaps)):
            lb = look_b if i == 0 else ""
            # The trailing open gap's minimum is checked after the way the piece matched
            # is final (rule 3): as an atomic group then a lookahead when the first piece
            # is the only one (its place is still searched for), and by ``find`` after
            # placing the last of several pieces (its place is final too).
            la = look_a if len(chunks) == 1 else ""
            single = len(chunk) == 1
            texts = chain_piece_texts(chunk, self._sets, not single)  # (the commonest pieces in one loop)
            if texts is not None:
                cap, bare, groups = texts
            else:
                em = Emitter(self._sets)
                cap = "".join(em.emit(it, path, not single, "regex") for path, it in chunk)
                bare = "".join(self._bare[path] for path, _ in chunk)
                groups = em.groups
            if la:
                cap, bare = f"(?>{cap})", f"(?>{bare})"
            fast = safe_for_re([it for _, it in chunk])
            ctext = f"(?s){lb}{cap}{la}"
            if fast and groups and not any(g.gap or g.tol is not None for g in groups):
                # ``re`` lacks only ``spans`` (every capture of a repeated group), which gap and
                # tolerance groups need, and timeouts, which a re-safe piece does not; groups do
                # not change what a pattern matches, so one compiled pattern scans and captures
                scan = re.compile(ctext)
                capture = _ReCapture(scan)
            else:
                text = f"(?s){lb}{bare}{la}"
                scan = re.compile(text) if fast else regex.compile(text)
                capture = regex.compile(ctext) if groups else None
            whole = chunk[0][0] if single and chunk[0][0] else None  # "" = the atom itself
            pieces.append(_Piece(scan, not fast, capture, groups, whole, gmin, gpath))
        return pieces

    def _texts(self, items: list, look_b: str, look_a: str) -> str:
        """One regex equivalent to the piecewise matcher (for baselines and tests)."""
        rx = ["(?>"]
        for path, it in items:
            if unbounded_gap(it):
                rx.append(")(?>")
            rx.append(self._bare[path])
        return "(?s)" + look_b + "".join(rx) + ")" + look_a

    @property
    def re2_text(self) -> str | None:
        """The closest google-re2 form of ``regex_text`` (None for ``~k``); made on first
        use, only benchmarks read it."""
        if self._re2_args is None:
            return None
        items = self._re2_args[0]
        return "(?s)" + "".join(Emitter(self._sets).emit(it, path, False, "re2", record=False) for path, it in items)

    # -- matching
    def find(self, symbols: np.ndarray, times: np.ndarray, *, deadline: float | None = None,
             text: str | None = None) -> list[AtomMatch]:
        """Every match of this atom in one motion's key sequence (leftmost, non-overlapping).

        symbols: int16 ``[n]``; times: float64 ``[n]`` seconds (used by ``@…s``).
        deadline: ``time.monotonic()`` value; past it ``QueryTimeout`` is raised.
        text: ``encode(symbols, alphabet size)`` when the caller has it already.
        """
        n = len(symbols)
        if n == 0:
            return []
        if text is None:
            text = encode(symbols, self._size)
        timeout = DEFAULT_SCAN_TIMEOUT_S if deadline is None else max(deadline - time.monotonic(), 1e-3)
        at_index = self._time_positions(times) if self._time_constraints else {}
        pieces = self._pieces
        k = len(pieces)
        if k == 1 and not pieces[0].groups and not self.edits:
            return self._find_plain(text, timeout)
        return self._chains(text, deadline, timeout,
                            lambda chain: self._accept(chain, text, symbols, at_index, timeout))

    def _chains(self, text: str, deadline: float | None, timeout: float, accept) -> list:
        """Every accepted chain of piece matches, leftmost and non-overlapping: ``accept``
        turns a chain into a match, or None to reject it (the scan then resumes one keyframe
        after its start)."""
        pieces = self._pieces
        k = len(pieces)
        n = len(text)
        # A piece's match at a place does not depend on where its search began, so a
        # search that failed from p fails from every later p, and a search from p that
        # found q answers every search from p..q: the scan stays near-linear.
        fail = [n + 1] * k
        cache: list = [None] * k
        out: list = []
        pos, steps = 0, 0
        try:
            while pos <= n:
                steps += 1
                if deadline is not None and steps % 256 == 0 and time.monotonic() > deadline:
                    raise TimeoutError
                m0 = pieces[0].search(text, pos, timeout)
                if m0 is None:
                    break
                chain, end = [m0], m0.end()
                for i in range(1, k):
                    p = end + pieces[i].gap_min
                    if p >= fail[i]:
                        chain = None
                        break
                    c = cache[i]
                    if c is not None and c[0] <= p <= c[1].start():
                        m = c[1]
                    else:
                        m = pieces[i].search(text, p, timeout)
                        if m is None:
                            fail[i] = p
                            chain = None
                            break
                        cache[i] = (p, m)
                    chain.append(m)
                    end = m.end()
                s = m0.start()
                if chain is not None and k > 1 and n - end < self._after:
                    chain = None  # the last piece's place is final; too few keyframes after it
                if chain is None or end == s:
                    pos = s + 1
                    continue
                am = accept(chain)
                if am is None:
                    pos = s + 1
                    continue
                out.append(am)
                pos = end
        except TimeoutError:
            raise QueryTimeout(f"query timed out scanning key {self.key!r} ({n} keyframes)") from None
        return out

    def find_fast(self, text: str, *, deadline: float | None = None) -> list[tuple]:
        """``[(m.start, m.end, m.score, starts) for m in find(...)]`` for a ``fast`` atom,
        without building the matches' elements (``match_at(text, starts)`` gives them for
        the few reported; ``starts``: where each piece matched, an int for one piece).

        text: the motion's keyframes, ``encode``d.
        """
        pc = self._pieces[0]
        timeout = DEFAULT_SCAN_TIMEOUT_S if deadline is None else max(deadline - time.monotonic(), 1e-3)
        if len(self._pieces) > 1:  # no tolerance groups (see ``fast``): the score is the gaps'
            def accept(chain):
                st, en = chain[0].start(), chain[-1].end()
                gap_kf = sum(chain[i].start() - chain[i - 1].end() for i in range(1, len(chain)))
                penalty = GAP_WEIGHT * gap_kf + TOLERANCE_WEIGHT * 0.0 + EDIT_WEIGHT * 0  # as in _accept
                return st, en - 1, max(0.0, 1.0 - penalty / (en - st)), tuple(m.start() for m in chain)
            return self._chains(text, deadline, timeout, accept)
        it = pc.scan.finditer(text, timeout=timeout) if pc.uses_regex else pc.scan.finditer(text)
        tol = self._fast_tol
        try:
            if not tol:
                return [(a, b - 1, 1.0, a) for a, b in (m.span() for m in it)]
            out = []
            for m in it:
                s, e = m.span()
                cm = pc.cap.match(text, s, timeout=timeout)
                tol_dev = 0.0  # as in _accept: per tolerance group, per span, in order
                for number, eps, center, terms in tol:
                    for a, b in cm.spans(number):
                        seg = text[a:b]
                        if eps == 1:
                            dev = (b - a) - seg.count(center)
                        else:
                            dev = sum(d * ((seg.count(lo) if lo else 0) + seg.count(hi)) for lo, hi, d in terms)
                        tol_dev += dev / eps
                penalty = GAP_WEIGHT * 0 + TOLERANCE_WEIGHT * tol_dev + EDIT_WEIGHT * 0
                out.append((s, e - 1, max(0.0, 1.0 - penalty / (e - s)), s))
            return out
        except TimeoutError:
            raise QueryTimeout(f"query timed out scanning key {self.key!r} ({len(text)} keyframes)") from None

    def match_at(self, text: str, starts) -> AtomMatch:
        """The match of a ``fast`` atom that ``find_fast`` found with its pieces at
        ``starts`` (its last item), with the elements ``_accept`` reports (a piece's match at
        a place does not depend on where the scan began; a fast atom's groups only report
        elements, so none of ``_accept``'s checks apply)."""
        t = DEFAULT_SCAN_TIMEOUT_S
        elements: list = []
        first, end = None, None
        for pc, st in zip(self._pieces, (starts,) if isinstance(starts, int) else starts):
            if pc.cap is not None:  # the same pattern with groups: the same span
                m = pc.cap.match(text, st, timeout=t)
            else:
                m = pc.scan.match(text, st, timeout=t) if pc.uses_regex else pc.scan.match(text, st)
            en = m.end()
            if end is not None and st > end and pc.gap_path is not None:  # the gap before this piece
                elements.append((pc.gap_path, end, st - 1))
            if pc.whole_path is not None and en > st:
                elements.append((pc.whole_path, st, en - 1))
            if pc.cap is not None:
                for g in pc.groups:
                    gs, ge = m.span(g.number)
                    if g.path is not None and 0 <= gs < ge:
                        elements.append((g.path, gs, ge - 1))
            first = st if first is None else first
            end = en
        elements.sort(key=lambda x: (x[1], x[2]))
        return AtomMatch(first, end - 1, elements=tuple(elements))

    def motions_with_start(self, text: str, offsets: list[int], ids: list[int], *,
                           deadline: float | None = None) -> list[int]:
        """The motions of ``ids`` in which this atom's first piece occurs at all: the others
        cannot match (``find`` starts every match with a search for that piece), so this is
        an exact filter, one C-level search per motion instead of a whole ``find``.

        text: every motion's keyframes encoded back to back (``encode``); motion ``m`` is
        ``text[offsets[m]:offsets[m + 1]]``. Searching with pos/endpos equals searching that
        slice unless the piece looks behind its start, and then (and for ``~k`` atoms) every
        motion of ``ids`` is kept.
        """
        pc = self._pieces[0]
        if self.edits or "(?<" in pc.scan.pattern:
            return list(ids)
        timeout = DEFAULT_SCAN_TIMEOUT_S if deadline is None else max(deadline - time.monotonic(), 1e-3)
        search = pc.scan.search
        out: list[int] = []
        try:
            for i in range(0, len(ids), 4096):  # the deadline is checked between blocks
                if deadline is not None and i and time.monotonic() > deadline:
                    raise TimeoutError
                block = ids[i:i + 4096]
                if pc.uses_regex:
                    out.extend(m for m in block if search(text, offsets[m], offsets[m + 1], timeout=timeout) is not None)
                else:
                    out.extend(m for m in block if search(text, offsets[m], offsets[m + 1]) is not None)
        except TimeoutError:
            raise QueryTimeout(f"query timed out scanning key {self.key!r}") from None
        return out

    def _find_plain(self, text: str, timeout: float) -> list[AtomMatch]:
        """The common case: one piece, nothing to capture, so every match scores 1."""
        pc = self._pieces[0]
        it = pc.scan.finditer(text, timeout=timeout) if pc.uses_regex else pc.scan.finditer(text)
        path = pc.whole_path
        try:
            if path is None:
                return [AtomMatch(m.start(), m.end() - 1) for m in it]
            return [AtomMatch(a, b - 1, elements=((path, a, b - 1),)) for a, b in (m.span() for m in it)]
        except TimeoutError:
            raise QueryTimeout(f"query timed out scanning key {self.key!r} ({len(text)} keyframes)") from None

    def _time_positions(self, times: np.ndarray) -> dict[float, int]:
        """Keyframe covering each ``@t``: the last keyframe at or before t (-1 if none)."""
        out = {}
        for pc in self._pieces:
            for g in pc.groups:
                for c in g.at:
                    if isinstance(c, ast.AtTime):
                        out[c.seconds] = int(np.searchsorted(times, c.seconds + 1e-9, side="right")) - 1
        return out

    def _accept(self, chain: list, text: str, symbols: np.ndarray, at_index: dict, timeout: float) -> AtomMatch | None:
        """The AtomMatch of one chain of piece matches, or None if a constraint rejects it."""
        s, e = chain[0].start(), chain[-1].end()
        elements, labels, refs = [], [], []
        gap_kf, tol_dev = 0, 0.0
        local: dict[str, tuple[int, int]] = {}
        pending_local = []
        for i, (m, pc) in enumerate(zip(chain, self._pieces)):
            if i > 0:  # the top-level gap before this piece
                a, b = chain[i - 1].end(), m.start()
                gap_kf += b - a
                if b > a and pc.gap_path is not None:
                    elements.append((pc.gap_path, a, b - 1))
            if pc.whole_path is not None and m.end() > m.start():
                elements.append((pc.whole_path, m.start(), m.end() - 1))
            if not pc.groups:
                continue
            if pc.cap is not None:
                m = pc.cap.match(text, m.start(), timeout=timeout)
            for g in pc.groups:
                gs, ge = m.span(g.number)
                if g.gap:
                    gap_kf += sum(b - a for a, b in m.spans(g.number))
                if g.tol is not None and g.tol[1] > 0:
                    c, eps = g.tol
                    for a, b in m.spans(g.number):
                        seg = text[a:b]  # a run of a few distinct values: count each once
                        tol_dev += sum(abs(ord(ch) - c) * seg.count(ch) for ch in set(seg)) / eps
                if gs < 0:
                    continue  # the element did not take part (an untaken alternative)
                for c in g.at:
                    if isinstance(c, ast.AtTime):
                        if not gs <= at_index[c.seconds] < ge:
                            return None
                    elif isinstance(c, ast.AtKeyframe):
                        if not gs <= c.index < ge:
                            return None
                    elif ge == gs:
                        return None
                    elif c.label in self._local_labels:
                        pending_local.append((c.label, gs, ge))
                    else:
                        refs.append((c.label, gs, ge - 1))
                if ge == gs:
                    if g.at:
                        return None
                    continue
                if g.path is not None:
                    elements.append((g.path, gs, ge - 1))
                if g.label is not None:
                    labels.append((g.label, gs, ge - 1))
                    local[g.label] = (gs, ge)
        for label, a, b in pending_local:
            if label not in local:
                return None
            la, lb = local[label]
            if not (a < lb and la < b):
                return None
        edits = sum(chain[0].fuzzy_counts) if self.edits else 0
        length = e - s
        penalty = GAP_WEIGHT * gap_kf + TOLERANCE_WEIGHT * tol_dev + EDIT_WEIGHT * edits
        score = max(0.0, 1.0 - penalty / (length + edits))
        elements.sort(key=lambda x: (x[1], x[2]))
        return AtomMatch(s, e - 1, score, edits, tuple(elements), tuple(labels), tuple(refs))


_LEAVES = (ast.Value, ast.Range, ast.Tolerance, ast.Set, ast.Any)
_CHAIN_LEAF = frozenset((ast.Value, ast.Range, ast.Tolerance, ast.Set))  # chain.py's element leaves


#: the tree paths of the first top-level items ("0", "1", ...)
_PATHS = tuple(str(i) for i in range(64))


def _top_facts(items: list) -> tuple[int, bool]:
    """(the fewest keyframes the core matches, whether it is a chain) from its top-level
    ``(path, node)`` items in one loop: ``min_len`` summed, and ``index.query.chain.is_chain``
    (tests/test_compile_fast.py holds the two equal): cut at unbounded gaps as
    ``regexgen.split_at_gaps`` (a gap right after one joins it), every piece not empty and
    each of its elements a value set or a repetition of one at least once, maybe tagged."""
    length = 0
    chain = True
    prev_gap = False
    empty = True  # the current piece has no element yet
    for _, p in items:
        t = type(p)
        if t is ast.Any or (t is ast.Repeat and type(p.item) is ast.Any):
            length += 1 if t is ast.Any else p.min
            if prev_gap or (t is ast.Repeat and p.max is None):
                if not prev_gap:  # a new piece begins: the one before must hold something
                    chain = chain and not empty
                    empty = True
                prev_gap = True
            else:
                chain = prev_gap = False  # a bounded gap inside a piece is no chain element
            continue
        prev_gap = False
        q = p.item if t is ast.Tagged else p
        tq = type(q)
        if tq is ast.Repeat and type(q.item) in _CHAIN_LEAF and q.min >= 1 and (q.max is None or q.max >= q.min):
            length += q.min
        elif tq in _CHAIN_LEAF:
            length += 1
        else:
            chain = False
            length += min_len(p)
        empty = False
    return length, chain and not empty


def _run_walk(p, sets: dict, out: list) -> None:
    """Append to ``out`` what ``CompiledAtomic.run_factors`` reads of ``p``: per element
    ``(symbol set, tail)`` (tail: an unbounded possessive stretch, after which the next run
    holds a value outside its set), None where a chunk of consecutive runs breaks."""
    while type(p) is ast.Tagged:
        p = p.item
    t = type(p)
    if t in _CHAIN_LEAF:
        out.append((sets[id(p)], False))
    elif t is ast.Seq:
        for it in p.items:
            _run_walk(it, sets, out)
    elif t is ast.Repeat and p.min >= 1:
        item = p.item
        while type(item) is ast.Tagged:
            item = item.item
        if type(item) in _CHAIN_LEAF:
            s = sets[id(item)]
            # one value: the whole stretch is inside one run; several: the stretch may span
            # runs, so only its first and last run join their neighbours
            if len(s) == 1:
                out.append((s, p.max is None))
            else:
                out.extend(((s, False), None, (s, p.max is None)))
        else:
            inner: list = []
            _run_walk(item, sets, inner)
            out.extend(inner)
            out.append(None)
            out.extend(inner)
    else:
        out.append(None)


def _check_fuzzy(p, key: str) -> None:
    """``~k`` runs the ``regex`` package's fuzzy matcher, whose backtracking through
    repeated groups can exhaust memory; allow only values, runs of one element, gaps,
    sequences and alternations (all that a performed query needs)."""
    if isinstance(p, _LEAVES):
        return
    if isinstance(p, ast.Repeat):
        if not isinstance(p.item, _LEAVES):
            raise QueryValueError(
                f"{key}: ~k works on values, runs (X+, X{{m,n}}), gaps, sequences and '|'; "
                "a repeated group such as (...)+ cannot take ~k"
            )
        return
    for c in ast.children(p):
        _check_fuzzy(c, key)


def _labels_of(p) -> set:
    """The labels (``$name``) defined anywhere in pattern ``p``."""
    out = set()
    stack = [p]
    while stack:
        x = stack.pop()
        if isinstance(x, ast.Seq):
            stack.extend(x.items)
        elif isinstance(x, ast.Alt):
            stack.extend(x.options)
        elif isinstance(x, ast.Tagged):
            if x.label is not None:
                out.add(x.label)
            stack.append(x.item)
        elif isinstance(x, ast.Repeat):
            stack.append(x.item)
    return out


def compile_atoms(query: ast.Query, alphabets: dict[str, Alphabet], facts: list | None = None) -> list[CompiledAtomic]:
    """One ``CompiledAtomic`` per atom of a validated query, in order (``facts``: the
    ``validate.AtomFacts`` of each atom, which spare the walks for its sets and labels)."""
    if facts is not None:
        return [CompiledAtomic(f.atom, alphabets[f.atom.key], i, f.labels, f.sets) for i, f in enumerate(facts)]
    out = []
    for i, a in enumerate(ast.atoms(query)):
        alphabet = check_key(a.key, alphabets)
        out.append(CompiledAtomic(a, alphabet, i, frozenset(_labels_of(a.pattern))))
    return out


def compile_query(query, alphabets: dict[str, Alphabet], *, within: float | None = None):
    """Compile text, a JSON tree (dict) or an ``ast`` tree into a ``CompiledQuery``.

    alphabets: the index's alphabets by key name. within: override of the Eq. 19 threshold
    (seconds). Raises the errors of ``index.query.errors``.
    """
    from index.query.evaluate import CompiledQuery  # evaluate imports this module

    if isinstance(query, str):
        tree = parse_simplified(query)
    elif isinstance(query, dict):
        tree = simplify(from_json(query))
    elif isinstance(query, ast.Query):
        tree = simplify(query)
    elif isinstance(query, ast.EXPR_TYPES):
        tree = simplify(ast.Query(query))
    else:
        raise QueryValueError(f"a query must be text, a JSON object or a tree, got {type(query).__name__}")
    facts: list = []
    validate(tree, alphabets, facts)
    if within is not None:
        tree = ast.Query(tree.expr, within)
    atoms = compile_atoms(tree, alphabets, facts)
    # a chain atom's regex (made only if the regex path matches it) is one character class
    # per element, linear in the query's length (itself limited); the others are checked
    total = 0
    for a in atoms:
        if a._chain_args is None:
            total += len(a.regex_text)
    if total > 200_000:
        raise QueryLimitError(f"query compiles to {total} characters of regular expression; the limit is 200000")
    return CompiledQuery(tree, atoms)

"""Per-key suffix array over run-length-compressed key sequences (a compressed suffix trie).

One key of a whole database is the concatenation of every motion's symbol sequence. Before
indexing, each motion's sequence is collapsed into its *runs* (``BF BF BF RF RF`` becomes
``BF RF``): the query language is run-oriented (``BF+`` is one run), real keys repeat a
value over many keyframes, and the suffix array shrinks by the mean run length. The run
text keeps a separator after every motion; every lookup stops at a separator, so no factor
is ever found across a motion boundary.

Lookups return a *superset* of the motions that contain a factor (a run of the text stands
for one or more keyframes, and run lengths are not consulted); the exact matcher confirms.

Arrays (``r`` runs in total, ``M`` motions, ``N = r + M``):

- ``text``   uint8 (uint16 when the alphabet has >= 255 symbols) ``[N]``: run symbols, each
  motion's runs followed by ``sep`` (the dtype's maximum value).
- ``sa``     int32 ``[r]``: start positions in ``text`` of every non-separator suffix, in
  lexicographic order (suffix order is decided only up to each motion's separator).
- ``lcp``    uint8 ``[r]``: ``lcp[i]`` = longest common prefix, in runs, of suffixes
  ``sa[i-1]`` and ``sa[i]`` (capped at 255; ``lcp[0] = 0``). Child boundaries of a trie node
  at depth ``d`` are the places where ``lcp == d``.
- ``sa_motion`` uint16/uint32 ``[r]``: the motion of suffix ``sa[i]`` (so the motions of a
  range are a contiguous slice, not a search per suffix).
- ``run_offsets`` int64 ``[M + 1]``: motion ``m``'s runs are ``text[run_offsets[m] :
  run_offsets[m + 1] - 1]`` (the last position is its separator).
- ``run_len`` uint8 ``[N]``: keyframes in each run (255 = 255 or more; 0 at separators), so a
  factor of single keyframes can be checked exactly (``keyframe_hits``).
- ``counts`` int64 ``[alphabet_size + 1]``: ``counts[c]`` = number of suffixes starting with a symbol
  ``< c`` (the root's children, so level 0 needs no search).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np
from numba import njit

from index.query.sets import keep_members, sorted_unique as unique_ids  # noqa: F401 (engine and tests use them from here)

#: LCPs are stored in one byte; deeper trie nodes fall back to binary search
LCP_CAP = 255
#: trie nodes alive at one depth before a lookup settles for a prefix of its factor
MAX_STATES = 64
#: run lengths are stored in one byte; 255 stands for 255 or more keyframes
LEN_CAP = 255
#: suffixes a keyframe lookup checks run lengths for, at most
LENGTH_CHECK_MAX = 8192
#: alphabets up to these sizes get a table of every two-run (three-run) factor's suffix range
#: (``KeySuffixIndex.grams``: (size + 1) * size**(g - 1) int64 each, a few ms to build)
GRAM2_MAX_SIZE = 64
GRAM3_MAX_SIZE = 16


def text_dtype(alphabet_size: int) -> np.dtype:
    """The dtype of a key's run text: uint8 below 255 symbols, else uint16; its maximum
    value is the separator (``KeySuffixIndex.sep``), so a table indexed by run values needs
    ``np.iinfo(dtype).max + 1`` entries (``index.query.chain.lut_width``)."""
    return np.dtype(np.uint8 if alphabet_size < 255 else np.uint16)


def run_lengths(symbols: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Collapse every motion's keyframe symbols into runs.

    symbols: int ``[n]`` all motions' symbols back to back; offsets: int64 ``[M + 1]``
    (motion ``m`` is ``symbols[offsets[m]:offsets[m + 1]]``).
    Returns (run_symbols ``[r]``, run_starts int64 ``[r]`` keyframe index of each run,
    motion_run_offsets int64 ``[M + 1]`` runs of motion ``m`` are ``[o[m], o[m + 1])``).
    """
    symbols = np.asarray(symbols)
    offsets = np.asarray(offsets, dtype=np.int64)
    n = len(symbols)
    starts = np.zeros(n, dtype=bool)
    if n:
        starts[0] = True
        starts[1:] = symbols[1:] != symbols[:-1]
        inner = offsets[(offsets > 0) & (offsets < n)]
        starts[inner] = True  # a motion always starts a new run
    run_starts = np.flatnonzero(starts).astype(np.int64)
    motion_run_offsets = np.searchsorted(run_starts, offsets, side="left").astype(np.int64)
    return symbols[run_starts], run_starts, motion_run_offsets


def suffix_array(text: np.ndarray) -> np.ndarray:
    """Suffix array of an integer text whose suffixes are all distinct (int64 ``[N]``).

    Prefix doubling (Manber-Myers with Larsson-Sadakane's trick): ranks are the index of
    the first suffix of each group in sorted order, and each round re-sorts only the
    suffixes still in groups of size > 1, by (rank, rank of the suffix ``k`` further on).
    Each round is one numpy argsort; no Python loop over suffixes. The caller guarantees
    distinct suffixes (here: every motion ends in its own unique separator value), which
    also bounds the rounds by log2 of the longest motion.
    """
    text = np.asarray(text, dtype=np.int64)
    n = len(text)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    sa = np.argsort(text, kind="stable").astype(np.int64)
    ts = text[sa]
    head = _group_heads(ts[1:] != ts[:-1], n)
    rank = np.empty(n, dtype=np.int64)
    rank[sa] = head
    k = 1
    while True:
        # positions (in sorted order) that belong to unfinished groups (size > 1)
        ends = np.flatnonzero(np.r_[head[1:] != head[:-1], True])
        sizes = np.diff(np.r_[-1, ends])
        unfinished = np.repeat(sizes > 1, sizes)
        active = np.flatnonzero(unfinished)
        if len(active) == 0:
            return sa
        suf = sa[active]
        nxt = suf + k
        second = np.where(nxt < n, rank[np.minimum(nxt, n - 1)], -1)
        first = head[active]
        # one int64 sort key: groups are < n and second ranks in [-1, n)
        order = np.argsort(first * (n + 1) + (second + 1))
        suf = suf[order]
        second = second[order]
        first = first[order]
        sa[active] = suf
        changed = np.ones(len(active), dtype=bool)
        changed[1:] = (first[1:] != first[:-1]) | (second[1:] != second[:-1])
        # new group head = index in full order of the first member of the (refined) group
        new_head = np.maximum.accumulate(np.where(changed, active, -1))
        head[active] = new_head
        rank[suf] = new_head
        k *= 2


def _group_heads(boundary: np.ndarray, n: int) -> np.ndarray:
    """Index of the first element of each element's group (boundary[i]: i+1 starts a group)."""
    starts = np.zeros(n, dtype=bool)
    starts[0] = True
    starts[1:] = boundary
    return np.maximum.accumulate(np.where(starts, np.arange(n), 0))


def lcp_array(text: np.ndarray, sa: np.ndarray, sep_positions: np.ndarray, cap: int = LCP_CAP) -> np.ndarray:
    """LCP of adjacent suffixes, capped at ``cap`` (uint8 ``[len(sa)]``, first entry 0).

    text: the stored uint8/uint16 run text; sep_positions: sorted positions of its
    separators (an LCP never runs past the end of a motion). Compares all adjacent pairs
    eight bytes at a time, keeping only the pairs still equal, so the work is about
    sum(lcp) / 8 vectorised steps in total.
    """
    cap = min(cap, LCP_CAP)  # stored in one byte
    text = np.ascontiguousarray(text)
    w = text.dtype.itemsize
    per_word = 8 // w
    lcp = np.zeros(len(sa), dtype=np.int64)
    if len(sa) < 2:
        return lcp.astype(np.uint8)
    buf = np.concatenate([text.view(np.uint8), np.zeros(8, dtype=np.uint8)])
    # an unaligned uint64 view starting at every symbol: word[i] = symbols i .. i+per_word-1
    words = np.ndarray(shape=(len(text),), dtype="<u8", buffer=buf, strides=(w,))
    a = sa[:-1].astype(np.int64)
    b = sa[1:].astype(np.int64)
    sep_positions = np.asarray(sep_positions, dtype=np.int64)
    limit = np.minimum(sep_positions[np.searchsorted(sep_positions, a)] - a,
                       sep_positions[np.searchsorted(sep_positions, b)] - b)
    limit = np.minimum(limit, cap)
    cur = np.zeros(len(a), dtype=np.int64)
    idx = np.flatnonzero(limit > 0)
    while len(idx):
        x = words[a[idx] + cur[idx]] ^ words[b[idx] + cur[idx]]
        same = x == 0
        diff = ~same
        xd = x[diff]
        lowest = xd & (~xd + np.uint64(1))  # isolate the lowest differing bit (little endian)
        first_byte = (np.log2(lowest.astype(np.float64)).astype(np.int64)) // 8
        cur[idx[diff]] += first_byte // w
        cur[idx[same]] += per_word
        idx = idx[same]
        idx = idx[cur[idx] < limit[idx]]
    lcp[1:] = np.minimum(cur, limit)
    return lcp.astype(np.uint8)


@dataclass(frozen=True, eq=False)
class KeySuffixIndex:
    """The suffix index of one key (see the module docstring for the arrays)."""

    text: np.ndarray
    sa: np.ndarray
    lcp: np.ndarray
    sa_motion: np.ndarray
    run_offsets: np.ndarray
    counts: np.ndarray
    run_len: np.ndarray

    @property
    def sep(self) -> int:
        return int(np.iinfo(self.text.dtype).max)

    @property
    def n_motions(self) -> int:
        return len(self.run_offsets) - 1

    @property
    def nbytes(self) -> int:
        return sum(int(a.nbytes) for a in (self.text, self.sa, self.lcp, self.sa_motion, self.run_offsets,
                                           self.counts, self.run_len))

    def ranges(self, factor: Sequence[frozenset[int]], max_states: int = MAX_STATES) -> list[tuple[int, int]]:
        """SA ranges ``[lo, hi)`` whose suffixes start with a run sequence that can hold
        ``factor`` (one symbol set per keyframe). A run of symbol ``c`` can absorb several
        consecutive factor elements that all contain ``c``; consecutive runs differ.

        When more than ``max_states`` trie nodes are alive at one depth, the walk stops and
        returns those nodes: every match passes through one of them, so the answer stays a
        superset (it just filters on a prefix of the factor).
        """
        exact = _run_symbols(factor, len(self.counts) - 1) if self._sa_view.dtype == np.int32 else None
        if exact is not None:
            # one run per element (single values, neighbours different): one range, its
            # first two or three runs read from ``grams``, the rest by binary search (for the
            # int32 suffix arrays the kernels are warmed for: an int64 one, from 2^31 runs,
            # keeps to the walk rather than compile more on its first query)
            if exact == ():
                return []
            b2, b3 = self.grams
            lo, hi = _exact_range(self._text_view, self._sa_view, self._counts_view, b2, b3,
                                  np.array(exact, dtype=np.int64))
            return [(lo, hi)] if lo < hi else []
        lo, hi, _, _, fin = self._walk_nodes(factor, max_states)
        return _merge(list(zip(lo[fin].tolist(), hi[fin].tolist())))

    @cached_property
    def grams(self) -> tuple[np.ndarray, np.ndarray]:
        """(b2, b3): the suffix ranges of every factor of two and of three runs, the trie's
        first levels after the root (``counts``), so that a lookup of a factor of single
        values starts that deep (``ranges``). b2 int64 ``[size * (size + 1)]``: the suffixes
        starting with runs ``(a, b)`` are ``b2[a * (size + 1) + b]`` up to the next entry
        (``b = size``: where ``a`` followed by its motion's separator begins); b3 the same for
        ``(a, b, c)`` at ``(a * size + b) * (size + 1) + c``. Empty above ``GRAM2_MAX_SIZE`` /
        ``GRAM3_MAX_SIZE`` symbols. Built on first use (``Index.warm``) by binary searches:
        ~1-4 ms per key at 350 h."""
        size = len(self.counts) - 1
        g = 3 if size <= GRAM3_MAX_SIZE else 2 if size <= GRAM2_MAX_SIZE else 1
        return _gram_bounds(self._text_view, self._sa_view, self._counts_view, size, g)

    def _walk(self, factor, max_states: int) -> list[tuple[int, int, tuple]]:
        """The trie walk behind ``ranges``: finished nodes ``(lo, hi, counts)``, where
        ``counts[i]`` is how many factor elements the node's ``i``-th run absorbed.

        Compiled (``_trie_walk``): at each depth, every live node is narrowed to the
        children whose symbol is in its next set by two binary searches per symbol over the
        node's range; a run may absorb several consecutive elements holding its symbol
        (the Python walk's rule). Nodes record their parent, and a finished node's counts are
        read back along that chain."""
        if not len(factor):
            return [(0, len(self.sa), ())]
        return self._counts_of(*self._walk_nodes(factor, max_states))

    def _walk_nodes(self, factor, max_states: int):
        """``_trie_walk``'s arrays for a non-empty factor (lo, hi, parent, took, fin)."""
        if not len(factor):
            z = np.zeros(1, dtype=np.int64)
            return z, z + len(self.sa), z - 1, z, z
        size = len(self.counts) - 1  # symbols outside the alphabet occur nowhere
        flat, ptr = [], [0]
        for st in factor:
            flat.extend(sorted(x for x in st if 0 <= x < size))
            ptr.append(len(flat))
        return _trie_walk(self._text_view, self._sa_view, self._counts_view, np.array(flat, dtype=np.int64),
                          np.array(ptr, dtype=np.int64), max_states)

    @staticmethod
    def _counts_of(lo, hi, parent, took, fin) -> list[tuple[int, int, tuple]]:
        """The finished nodes ``(lo, hi, counts)`` of a walk's arrays, counts read back along
        each node's chain of parents."""
        lo, hi, parent, took = lo.tolist(), hi.tolist(), parent.tolist(), took.tolist()
        out = []
        for i in fin.tolist():
            counts, j = [], i
            while j >= 0:
                counts.append(took[j])
                j = parent[j]
            out.append((lo[i], hi[i], tuple(reversed(counts))))
        return out

    @cached_property
    def _text_view(self) -> np.ndarray:
        return np.asarray(self.text).view(np.ndarray)

    @cached_property
    def _sa_view(self) -> np.ndarray:
        return np.asarray(self.sa).view(np.ndarray)

    @cached_property
    def _run_len_view(self) -> np.ndarray:
        return np.asarray(self.run_len).view(np.ndarray)

    @cached_property
    def _sa_motion_view(self) -> np.ndarray:
        return np.asarray(self.sa_motion).view(np.ndarray)

    @cached_property
    def _counts_view(self) -> np.ndarray:
        return np.asarray(self.counts, dtype=np.int64).view(np.ndarray)

    def keyframe_hits(self, factor: Sequence[frozenset[int]], max_states: int = MAX_STATES,
                      max_fraction: float = 0.25) -> np.ndarray | None:
        """Like ``motion_hits(ranges(factor))`` but checking run lengths: each factor element
        is exactly one keyframe, so a run inside the match must be as long as the number of
        elements it absorbed (the first and last runs at least as long). Without the walk
        being cut short (``max_states``) and under ``LENGTH_CHECK_MAX`` suffixes this is
        exact keyframe-level containment.
        """
        nodes = self._walk_nodes(factor, max_states)
        lo, hi, fin = nodes[0], nodes[1], nodes[4]
        merged = _merge(list(zip(lo[fin].tolist(), hi[fin].tolist())))
        total = sum(hi - lo for lo, hi in merged)
        if total > max_fraction * len(self.sa):
            return None
        if total > LENGTH_CHECK_MAX:
            # checking lengths costs a gather per suffix; past this many it is not worth it
            # (such a factor filters little), and the run-level answer is a superset
            return self.motion_hits(merged, max_fraction)
        done = self._counts_of(*nodes) if len(factor) else [(0, len(self.sa), ())]
        run_len = self._run_len_view
        sa_motion = self._sa_motion_view
        # one compiled pass per node (``_length_checked``): a middle run holds exactly its
        # count of keyframes (255 means >= 255), the first and last at least theirs
        parts = [_length_checked(self._sa_view, run_len, sa_motion, lo, hi, np.array(counts, dtype=np.int64), LEN_CAP)
                 for lo, hi, counts in done]
        if not parts:
            return np.zeros(0, dtype=self.sa_motion.dtype)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def motions(self, factor: Sequence[frozenset[int]], max_states: int = MAX_STATES,
                max_fraction: float = 0.25) -> np.ndarray:
        """Sorted unique motion ids (int64) that can contain ``factor`` (a superset).

        A factor found at more than ``max_fraction`` of all suffixes filters almost nothing;
        it answers "every motion" instead of gathering that many motion ids.
        """
        return self.motions_of_ranges(self.ranges(factor, max_states), max_fraction)

    def motions_of_ranges(self, rs: list[tuple[int, int]], max_fraction: float = 0.25) -> np.ndarray:
        """Sorted unique motion ids (int64) of the suffixes in SA ranges ``rs``."""
        hits = self.motion_hits(rs, max_fraction)
        return np.arange(self.n_motions, dtype=np.int64) if hits is None else unique_ids(hits, self.n_motions)

    def motion_hits(self, rs: list[tuple[int, int]], max_fraction: float = 0.25) -> np.ndarray | None:
        """Motion ids of the suffixes in SA ranges ``rs``, unsorted and repeated (a view when
        there is one range); None when they cover more than ``max_fraction`` of all suffixes
        (then the factor filters almost nothing: "every motion")."""
        total = sum(hi - lo for lo, hi in rs)
        if total > max_fraction * len(self.sa):
            return None
        if len(rs) == 1:
            return np.asarray(self.sa_motion[rs[0][0]:rs[0][1]]).view(np.ndarray)
        if not rs:
            return np.zeros(0, dtype=self.sa_motion.dtype)
        return np.concatenate([np.asarray(self.sa_motion[lo:hi]) for lo, hi in rs])


@njit(cache=True, nogil=True)
def _room(a, n):  # pragma: no cover - compiled
    """``a`` (1-D or 2-D, rows) with room for row ``n``: doubled when full."""
    if n < a.shape[0]:
        return a
    b = np.empty((2 * a.shape[0],) + a.shape[1:], dtype=a.dtype)
    b[:n] = a[:n]
    return b


@njit(cache=True, nogil=True)
def _trie_walk(text, sa, counts, syms, ptr, max_states):  # pragma: no cover - compiled
    """``KeySuffixIndex._walk`` compiled. Nodes are rows ``(lo, hi, parent node, elements
    its run absorbed, next factor position)`` of a growing array; returns (lo, hi, parent,
    took) of every node made and the rows of the finished ones, in the order the Python
    walk finished them (``fin``). syms/ptr: factor element ``i``'s symbols (sorted, inside
    the alphabet) are ``syms[ptr[i]:ptr[i + 1]]``."""
    m = ptr.shape[0] - 1
    node = np.empty((64, 5), dtype=np.int64)
    fin = np.empty(64, dtype=np.int64)
    live = np.empty(1, dtype=np.int64)  # nodes alive at this depth
    n = nf = nl = depth = 0
    while True:
        # children of every live node (depth 0: the root, from the counts table)
        new_live = np.empty(4 * nl + 16, dtype=np.int64)
        nn = 0
        for li in range(nl if depth > 0 else 1):
            if depth == 0:
                pos, plo, phi, pi = 0, 0, 0, -1
            else:
                pi = live[li]
                plo, phi, pos = node[pi, 0], node[pi, 1], node[pi, 4]
            for q in range(ptr[pos], ptr[pos + 1]):
                c = syms[q]
                if depth == 0:
                    a, b = counts[c], counts[c + 1]
                else:
                    a, b = plo, phi
                    while a < b:  # first suffix whose symbol at depth is >= c
                        h = (a + b) >> 1
                        if text[sa[h] + depth] < c:
                            a = h + 1
                        else:
                            b = h
                    s0 = a
                    b = phi
                    while a < b:  # first suffix whose symbol at depth is > c
                        h = (a + b) >> 1
                        if text[sa[h] + depth] <= c:
                            a = h + 1
                        else:
                            b = h
                    plo = a  # the next (larger) symbol lies after this child
                    a, b = s0, a
                if a >= b:
                    continue
                # the run of c takes factor[pos], and the following elements holding c,
                # each stopping point a node
                p = pos + 1
                while True:
                    node = _room(node, n)
                    node[n, 0], node[n, 1], node[n, 2], node[n, 3], node[n, 4] = a, b, pi, p - pos, p
                    if p == m:
                        fin = _room(fin, nf)
                        fin[nf] = n
                        nf += 1
                        n += 1
                        break
                    new_live = _room(new_live, nn)
                    new_live[nn] = n
                    nn += 1
                    n += 1
                    held = False  # does the next element hold c too (then the run may take it)
                    for x in range(ptr[p], ptr[p + 1]):
                        if syms[x] == c:
                            held = True
                    if not held:
                        break
                    p += 1
        live, nl = new_live, nn
        depth += 1
        if nl == 0:
            break
        if nl > max_states:
            # too wide: the live nodes answer for the prefix walked so far
            for li in range(nl):
                fin = _room(fin, nf)
                fin[nf] = live[li]
                nf += 1
            break
    return node[:n, 0].copy(), node[:n, 1].copy(), node[:n, 2].copy(), node[:n, 3].copy(), fin[:nf]


def _run_symbols(factor, size: int) -> tuple | None:
    """The factor's symbols when every set of it is one symbol and neighbours differ (each
    element is then exactly one run of the text: a plain pattern of runs), ``()`` when some
    symbol lies outside the alphabet (it occurs nowhere); else None (the trie walk's case)."""
    out = []
    prev = -1
    for st in factor:
        if len(st) != 1:
            return None
        (c,) = st
        if c == prev:
            return None
        prev = c
        out.append(c)
    if len(out) < 2:
        return None
    return tuple(out) if all(0 <= c < size for c in out) else ()


@njit(cache=True, nogil=True, inline="always")
def _lower(text, sa, a, b, depth, c):  # pragma: no cover - compiled
    """The first suffix of ``sa[a:b]`` (sorted at ``depth``) whose run at ``depth`` is >= c."""
    while a < b:
        h = (a + b) >> 1
        if text[sa[h] + depth] < c:
            a = h + 1
        else:
            b = h
    return a


@njit(cache=True, nogil=True)
def _gram_bounds(text, sa, counts, size, g):  # pragma: no cover - compiled
    """``KeySuffixIndex.grams`` for levels up to ``g`` (2 or 3; 1: none)."""
    b2 = np.zeros(size * (size + 1) if g >= 2 else 0, dtype=np.int64)
    b3 = np.zeros(size * size * (size + 1) if g >= 3 else 0, dtype=np.int64)
    if g < 2:
        return b2, b3
    for a in range(size):
        lo, hi = counts[a], counts[a + 1]
        for b in range(size + 1):
            lo = _lower(text, sa, lo, hi, 1, b)
            b2[a * (size + 1) + b] = lo
    if g < 3:
        return b2, b3
    for a in range(size):
        for b in range(size):
            i = a * (size + 1) + b
            lo, hi = b2[i], b2[i + 1]
            for c in range(size + 1):
                lo = _lower(text, sa, lo, hi, 2, c)
                b3[(a * size + b) * (size + 1) + c] = lo
    return b2, b3


@njit(cache=True, nogil=True)
def _exact_range(text, sa, counts, b2, b3, syms):  # pragma: no cover - compiled
    """The suffix range ``(lo, hi)`` of the runs ``syms`` (each inside the alphabet, at least
    two, neighbours different): its first two or three runs' range from the tables
    (``_gram_bounds``; the counts without them), then two binary searches per further run."""
    size = counts.shape[0] - 1
    k = syms.shape[0]
    if b3.shape[0] > 0 and k >= 3:
        i = (syms[0] * size + syms[1]) * (size + 1) + syms[2]
        lo, hi, d = b3[i], b3[i + 1], 3
    elif b2.shape[0] > 0:
        i = syms[0] * (size + 1) + syms[1]
        lo, hi, d = b2[i], b2[i + 1], 2
    else:
        lo, hi, d = counts[syms[0]], counts[syms[0] + 1], 1
    while d < k and lo < hi:
        c = syms[d]
        lo = _lower(text, sa, lo, hi, d, c)
        hi = _lower(text, sa, lo, hi, d, c + 1)
        d += 1
    return lo, hi


@njit(cache=True, nogil=True, inline="always")
def _runs_fit(p, run_len, least, most, cap):  # pragma: no cover - compiled
    """Whether the runs from run position ``p`` can hold ``least[i]``..``most[i]`` keyframes
    each (``most`` -1: any number; a stored ``cap`` stands for ``cap`` or more): the middle
    runs within their bounds, the first and last at least ``least``."""
    k = least.shape[0]
    for i in range(k):
        length = np.int64(run_len[p + i])
        if 0 < i < k - 1:
            if length == cap:
                if 0 <= most[i] < cap:
                    return False
            elif length < least[i] or (most[i] >= 0 and length > most[i]):
                return False
        elif not (length >= least[i] or length == cap):
            return False
    return True


@njit(cache=True, nogil=True)
def _length_checked(sa, run_len, sa_motion, lo, hi, counts, cap):  # pragma: no cover - compiled
    """The motions (``sa_motion``'s dtype) of the suffixes ``sa[lo:hi]`` whose runs have the
    keyframes ``counts`` asks for (``KeySuffixIndex.keyframe_hits``): the middle runs exactly
    ``counts[i]`` (a stored ``cap`` stands for ``cap`` or more), the first and last at least
    that many."""
    out = np.empty(hi - lo, dtype=sa_motion.dtype)
    n = 0
    for x in range(lo, hi):
        if _runs_fit(np.int64(sa[x]), run_len, counts, counts, cap):
            out[n] = sa_motion[x]
            n += 1
    return out[:n]


@njit(cache=True, nogil=True)
def runs_fitting(sa, run_len, sa_motion, lo, hi, least, most, cap):  # pragma: no cover - compiled
    """(positions, motions), int64, of the suffixes ``sa[lo:hi]`` whose runs can hold
    ``least``..``most`` keyframes each (``_runs_fit``), in suffix order: a chain piece's
    occurrences with run lengths it cannot take left out (``KeySuffixIndex.fitting``)."""
    pos = np.empty(hi - lo, dtype=np.int64)
    mo = np.empty(hi - lo, dtype=np.int64)
    n = 0
    for x in range(lo, hi):
        q = np.int64(sa[x])
        if _runs_fit(q, run_len, least, most, cap):
            pos[n] = q
            mo[n] = sa_motion[x]
            n += 1
    return pos[:n], mo[:n]


@njit(cache=True, nogil=True)
def occurrence_rows(sa, run_len, sa_motion, lo, hi, least, most, cap, mask, mark, packed):  # pragma: no cover - compiled
    """The suffixes of the ranges ``sa[lo[i]:hi[i]]`` (int64 ``[k]`` each) whose motion is in
    ``mask`` (bool ``[M]``; empty: every motion) and whose runs can hold ``least``..``most``
    keyframes each (``_runs_fit``; empty: any; ``run_len`` is only read then), in suffix
    order, as int64 ``position << 32 | motion`` when ``packed`` (sorted, they are in text order;
    ``walk.split_keys``), else the positions; each one's motion is set in ``mark`` (bool
    ``[M]``; empty: none). One pass over the ranges for what a piece's occurrences or anchors
    need (``chain.piece_starts``, ``chain.joined_starts``, ``index.query.deep``): no slice,
    gather or filter array per step."""
    total = 0
    for i in range(lo.shape[0]):
        total += hi[i] - lo[i]
    out = np.empty(total, dtype=np.int64)
    use_mask = mask.shape[0] > 0
    use_mark = mark.shape[0] > 0
    bounded = least.shape[0] > 0
    k = 0
    for i in range(lo.shape[0]):
        for x in range(lo[i], hi[i]):
            m = np.int64(sa_motion[x])
            if use_mask and not mask[m]:
                continue
            q = np.int64(sa[x])
            if bounded and not _runs_fit(q, run_len, least, most, cap):
                continue
            out[k] = (q << 32) | m if packed else q
            if use_mark:
                mark[m] = True
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def joined_rows(sa, run_len, sa_motion, lo, hi, rp, least, most, bp, order, n_motions, cap):  # pragma: no cover - compiled
    """The occurrences of several run factors (a chain's pieces, ``chain.joined_keys``) in
    the motions that hold all of them: factor ``i``'s ranges are ``sa[lo[r]:hi[r]]`` for ``r``
    in ``rp[i]:rp[i + 1]``, its run bounds ``least``/``most`` ``[bp[i]:bp[i + 1]]`` (empty:
    any; see ``occurrence_rows``). The factors are listed in ``order`` (rarest first), each
    only in the motions every factor before it was found in (a byte per motion: how many
    factors were found there so far, so at most 254 factors), then the earlier lists are cut
    to the motions holding every factor (the last list's all are).

    Returns (factor 0's ``position << 32 | motion`` keys, int64; the other factors' positions,
    int32 (below 2^31), factor after factor; their bounds ``[F + 1]``, factor ``i``'s at
    ``ob[i]:ob[i + 1]``, empty for factor 0), each factor's in suffix order (unsorted)."""
    F = rp.shape[0] - 1
    stamp = np.zeros(n_motions, dtype=np.uint8)
    total = 0
    for r in range(lo.shape[0]):
        total += hi[r] - lo[r]
    found = np.empty(total, dtype=np.int64)  # every list's keys, in ``order``
    fp = np.zeros(F + 1, dtype=np.int64)
    ob = np.zeros(F + 1, dtype=np.int64)
    k = 0
    for t in range(F):
        i = order[t]
        lb, mb = least[bp[i]:bp[i + 1]], most[bp[i]:bp[i + 1]]
        bounded = lb.shape[0] > 0
        for r in range(rp[i], rp[i + 1]):
            for x in range(lo[r], hi[r]):
                m = np.int64(sa_motion[x])
                if stamp[m] < t:  # (>= t: found by every factor before; t + 1: by this one too)
                    continue
                q = np.int64(sa[x])
                if bounded and not _runs_fit(q, run_len, lb, mb, cap):
                    continue
                found[k] = (q << 32) | m
                stamp[m] = t + 1
                k += 1
        fp[t + 1] = k
        if k == fp[t]:  # none: no motion holds every factor
            return found[:0], np.zeros(0, dtype=np.int32), ob
    rank = np.empty(F, dtype=np.int64)  # where each factor comes in ``order``
    for t in range(F):
        rank[order[t]] = t
    t0 = rank[0]
    key = np.empty(fp[t0 + 1] - fp[t0], dtype=np.int64)
    pos = np.empty(k - key.shape[0], dtype=np.int32)
    n = 0
    for i in range(F):  # the lists, factor after factor, in the motions holding every factor
        t = rank[i]
        last = t == F - 1
        for x in range(fp[t], fp[t + 1]):
            if last or stamp[found[x] & 0xFFFFFFFF] == F:
                if i == 0:
                    key[n] = found[x]
                else:
                    pos[n] = found[x] >> 32
                n += 1
        if i == 0:
            key = key[:n]
            n = 0
        else:
            ob[i + 1] = n
    return key, pos[:n], ob


def warm_up(kinds=None) -> None:
    """Compile (or load the cached compilation of) the trie walk for the text types asked
    for: ``kinds`` holds ``(text dtype, writable)`` pairs (default: uint8 and uint16, writable
    and read-only). A memory-mapped index's arrays are read-only, and numba compiles a
    version per signature (read-only is part of it), so ``Index.warm`` asks for just the
    kinds its keys hold."""
    if kinds is None:
        kinds = [(dt, w) for dt in (np.uint8, np.uint16) for w in (True, False)]
    for dt, writable in kinds:
        text = np.array([0, np.iinfo(dt).max], dtype=dt)
        sa, counts = np.zeros(1, dtype=np.int32), np.array([0, 1], dtype=np.int64)
        for a in (text, sa, counts):
            a.flags.writeable = writable
        _trie_walk(text, sa, counts, np.zeros(2, dtype=np.int64), np.array([0, 1, 2], dtype=np.int64), 64)
        b2, b3 = _gram_bounds(text, sa, counts, 1, 3)
        _exact_range(text, sa, counts, b2, b3, np.zeros(2, dtype=np.int64))
        run_len = np.zeros(2, dtype=np.uint8)
        run_len.flags.writeable = writable
        for mdt in (np.uint16, np.uint32):  # motions per suffix: uint16 below 65,536 motions
            sa_motion = np.zeros(1, dtype=mdt)
            sa_motion.flags.writeable = writable
            _length_checked(sa, run_len, sa_motion, 0, 1, np.ones(1, dtype=np.int64), LEN_CAP)
            one = np.ones(1, dtype=np.int64)
            runs_fitting(sa, run_len, sa_motion, 0, 1, one, one, LEN_CAP)
            none, flags = np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.bool_)
            for packed in (True, False):
                occurrence_rows(sa, run_len, sa_motion, one - 1, one, none, none, LEN_CAP, flags, flags, packed)
            two = np.array([0, 1, 2], dtype=np.int64)
            joined_rows(sa, run_len, sa_motion, np.zeros(2, dtype=np.int64), np.ones(2, dtype=np.int64), two, one,
                        one, np.array([0, 1, 1], dtype=np.int64), two[:2], 1, LEN_CAP)


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Sorted, non-overlapping union of half-open ranges."""
    out: list[tuple[int, int]] = []
    for lo, hi in sorted(ranges):
        if out and lo <= out[-1][1]:
            if hi > out[-1][1]:
                out[-1] = (out[-1][0], hi)
        else:
            out.append((lo, hi))
    return out


#: text positions (runs plus one separator per motion) an int32 suffix array can hold
MAX_TEXT_POSITIONS = int(np.iinfo(np.int32).max)


def build_key_index(symbols: np.ndarray, offsets: np.ndarray, alphabet_size: int) -> KeySuffixIndex:
    """Build the suffix index of one key.

    symbols: int ``[n]`` every motion's symbols back to back, each in ``[0, alphabet_size)``;
    offsets: int64 ``[M + 1]`` motion boundaries into ``symbols``.
    """
    symbols = np.asarray(symbols)
    offsets = np.asarray(offsets, dtype=np.int64)
    if len(symbols) and (symbols.min() < 0 or symbols.max() >= alphabet_size):
        raise ValueError(f"symbols outside [0, {alphabet_size}): min {symbols.min()}, max {symbols.max()}")
    dtype = text_dtype(alphabet_size)
    if alphabet_size >= np.iinfo(np.uint16).max:
        raise ValueError(f"alphabet of {alphabet_size} symbols is too large (max 65534)")
    sep = int(np.iinfo(dtype).max)
    run_syms, run_starts, mro = run_lengths(symbols, offsets)
    n_motions = len(offsets) - 1
    r = len(run_syms)
    # the suffix array holds positions in the text, which has a separator after every motion
    if r + n_motions > MAX_TEXT_POSITIONS:
        raise ValueError(f"key has {r} runs in {n_motions} motions, {r + n_motions} text positions: "
                         f"more than an int32 suffix array holds")
    # text with one separator after each motion: motion m's runs shift by m
    text_offsets = mro + np.arange(n_motions + 1)
    keep = np.ones(r + n_motions, dtype=bool)
    sep_pos = text_offsets[1:] - 1
    keep[sep_pos] = False
    work = np.empty(r + n_motions, dtype=np.int64)
    work[keep] = run_syms
    # unique separators (> every symbol) make every suffix distinct and stop comparisons
    work[sep_pos] = alphabet_size + np.arange(n_motions)
    sa = suffix_array(work)[:r]  # separator suffixes sort last; drop them
    text = np.where(keep, work, sep).astype(dtype)
    lcp = lcp_array(text, sa, sep_pos)
    counts = np.zeros(alphabet_size + 1, dtype=np.int64)
    np.cumsum(np.bincount(run_syms.astype(np.int64), minlength=alphabet_size), out=counts[1:])
    run_len = np.zeros(r + n_motions, dtype=np.uint8)
    run_len[keep] = np.minimum(np.diff(np.r_[run_starts, len(symbols)]), LEN_CAP)
    motion_dtype = np.uint16 if n_motions <= np.iinfo(np.uint16).max + 1 else np.uint32
    sa_motion = (np.searchsorted(text_offsets, sa, side="right") - 1).astype(motion_dtype)
    return KeySuffixIndex(text, sa.astype(np.int32), lcp, sa_motion, text_offsets.astype(np.int64), counts, run_len)

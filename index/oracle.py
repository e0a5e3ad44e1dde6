"""The brute-force oracle: a ``Searcher`` over raw key sequences, no index at all.

Every motion is a candidate for every atom and ``CompiledAtomic.find`` decides, so the
oracle's answers are the query semantics by definition; property tests hold the index to
them. It is also a usable searcher for small collections and for tests.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from keys.alphabet import Alphabet
from keys.sequence import MotionKeys

from index.api import SearchPage
from index.query import compile_query
from index.query.compile import CompiledAtomic
from index.query.evaluate import MotionBest

_EMPTY_SYMBOLS = np.zeros(0, dtype=np.int16)
_EMPTY_TIMES = np.zeros(0, dtype=np.float64)


class Oracle:
    """``Searcher`` and ``MatchSource`` over ``motion_keys`` (motion id = list position)."""

    def __init__(self, motion_keys: list[MotionKeys], alphabets: dict[str, Alphabet]):
        self.motion_keys = list(motion_keys)
        self.alphabets = dict(alphabets)
        self._ids = np.arange(len(self.motion_keys), dtype=np.int64)

    # -- MatchSource
    def motion_ids(self) -> np.ndarray:
        return self._ids

    def candidates(self, atom: CompiledAtomic) -> np.ndarray:
        return self._ids

    def sequence(self, key: str, motion_id: int) -> tuple[np.ndarray, np.ndarray]:
        seq = self.motion_keys[motion_id].sequences.get(key)
        if seq is None:
            return _EMPTY_SYMBOLS, _EMPTY_TIMES
        return seq.symbols, seq.times

    def motion_name(self, motion_id: int) -> str:
        return self.motion_keys[motion_id].name

    # -- Searcher
    def info(self) -> dict[str, Any]:
        return {
            "kind": "oracle",
            "motions": len(self.motion_keys),
            "hours": sum(m.duration for m in self.motion_keys) / 3600.0,
            "keys": sorted(self.alphabets),
            "alphabets": {k: a.to_json() for k, a in sorted(self.alphabets.items())},
        }

    def search(self, query: str | dict, *, limit: int = 100, offset: int = 0,
               time_budget_s: float | None = None) -> SearchPage:
        t = time.monotonic()
        deadline = None if time_budget_s is None else t + time_budget_s
        compiled = compile_query(query, self.alphabets)
        results = compiled.evaluate(self, deadline=deadline)
        page = tuple(results[offset: offset + limit])
        return SearchPage(page, len(results), offset, (time.monotonic() - t) * 1000.0,
                          {"candidates": len(self.motion_keys)})

    def motion_best(self, query: str | dict, *, time_budget_s: float | None = None) -> MotionBest:
        """Each motion's best match of ``query`` (``index.query.evaluate.MotionBest``): the
        first result of ``search``'s ranked list in every motion, as arrays."""
        deadline = None if time_budget_s is None else time.monotonic() + time_budget_s
        return compile_query(query, self.alphabets).motion_best(self, deadline=deadline)

"""Each motion's best match of one query, as arrays, from a searcher that holds the data
(``index.query.evaluate.MotionBest``): what the fused search (``index.fuse``) needs of an
atom, without the engine building a ``Result`` per match.

``index.engine.Index`` and ``index.oracle.Oracle`` have it as a method (``motion_best``); a
searcher without it (a remote client, a fake) has none: :func:`motion_best_fn` returns None
and the fusion searches pages.
"""
from __future__ import annotations

from typing import Any, Callable

from index.query.evaluate import MotionBest

#: ``(query, time_budget_s) -> MotionBest``
MotionBestFn = Callable[[Any, "float | None"], MotionBest]


def index_motion_best(index, query: str | dict, time_budget_s: float | None = None) -> MotionBest:
    """``Index.motion_best`` (kept as a function for callers that hold an index)."""
    return index.motion_best(query, time_budget_s=time_budget_s)


def motion_best_fn(searcher) -> MotionBestFn | None:
    """The searcher's per-motion best matches as ``fn(query, time_budget_s)``: its own
    ``motion_best`` method (``index.engine.Index``, ``index.oracle.Oracle``), else None (the
    searcher only answers pages: a remote client, a fake)."""
    own = getattr(searcher, "motion_best", None)
    if callable(own):
        return lambda q, budget: own(q, time_budget_s=budget)
    return None

"""Each motion's best match of one query, as arrays, from a searcher that holds the data
(``index.query.evaluate.MotionBest``): what the fused search (``index.fuse``) needs of an
atom, without the engine building a ``Result`` per match.

``index.oracle.Oracle`` has it as a method (``motion_best``); for ``index.engine.Index``
(whose module is not this one's) :func:`index_motion_best` mirrors ``Index.search``: the same
compile cache, size limits, candidates and time budget. A searcher with neither (a remote
client, a fake) has none: :func:`motion_best_fn` returns None and the fusion searches pages.
"""
from __future__ import annotations

import time
from typing import Any, Callable

from index.query.evaluate import MotionBest

#: ``(query, time_budget_s) -> MotionBest``
MotionBestFn = Callable[[Any, "float | None"], MotionBest]


def index_motion_best(index, query: str | dict, time_budget_s: float | None = None) -> MotionBest:
    """``MotionBest`` of ``query`` on an ``index.engine.Index``: what ``Index.search`` ranks,
    one best row per motion. The same errors as ``Index.search`` (query too large, unknown
    key, ``QueryTimeout`` past the budget, default ``DEFAULT_TIME_BUDGET_S``)."""
    from index.engine import DEFAULT_TIME_BUDGET_S, _Narrowed, query_candidates

    budget = DEFAULT_TIME_BUDGET_S if time_budget_s is None else float(time_budget_s)
    deadline = time.monotonic() + budget
    compiled = index._compile(query)  # Index.search's cache and size limit
    cands = query_candidates(compiled, index.source)
    return compiled.motion_best(_Narrowed(index.source, cands), deadline=deadline)


def motion_best_fn(searcher) -> MotionBestFn | None:
    """The searcher's per-motion best matches as ``fn(query, time_budget_s)``: its own
    ``motion_best`` method when it has one, :func:`index_motion_best` for an
    ``index.engine.Index``, else None (the searcher only answers pages)."""
    own = getattr(searcher, "motion_best", None)
    if callable(own):
        return lambda q, budget: own(q, time_budget_s=budget)
    try:
        from index.engine import Index
    except ImportError:  # pragma: no cover - the engine is part of the package
        return None
    if isinstance(searcher, Index):
        return lambda q, budget: index_motion_best(searcher, q, budget)
    return None

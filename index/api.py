"""What an index answers with, and the interface the server and tests program against.

One ``Searcher`` interface is served by a loaded index, by the brute-force oracle and by test
fakes (after zoekt's Searcher).
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Callable, Protocol


@dataclass(frozen=True)
class ElementMatch:
    """Where one element of the query matched: its key, its position in the query tree
    (``path``, a dotted string such as ``"0.2"``), and the keyframe span and times (s)."""

    key: str
    path: str
    start_keyframe: int
    end_keyframe: int
    start_time: float
    end_time: float


@dataclass(frozen=True)
class Result:
    """One matching clip or sub-clip.

    start/end are keyframe indices into the motion's keyframes (end inclusive) and the
    corresponding times in seconds from the start of the motion. ``score`` is in [0, 1],
    1 = exact fit (used to rank; exact queries score by length and gaps).
    """

    motion_id: int
    motion_name: str
    start_keyframe: int
    end_keyframe: int
    start_time: float
    end_time: float
    score: float = 1.0
    matches: tuple[ElementMatch, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "motion_id": self.motion_id,
            "motion": self.motion_name,
            "start": {"keyframe": self.start_keyframe, "time": self.start_time},
            "end": {"keyframe": self.end_keyframe, "time": self.end_time},
            "score": self.score,
            "matches": [m.__dict__ for m in self.matches],
        }


@dataclass(frozen=True)
class SearchPage:
    """``results[offset : offset + limit]`` of ``total`` results, ranked best first."""

    results: tuple[Result, ...]
    total: int
    offset: int = 0
    elapsed_ms: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "total": self.total,
            "offset": self.offset,
            "elapsed_ms": self.elapsed_ms,
            "results": [r.to_json() for r in self.results],
        }

    @classmethod
    def lazy(cls, build: Callable[[], tuple[Result, ...]], total: int, offset: int = 0, elapsed_ms: float = 0.0,
             stats: dict[str, Any] | None = None) -> "SearchPage":
        """A page whose ``results`` are ``build()``, called on their first read (then kept):
        an engine's page of 100 results is 0.3-0.5 ms of Python objects, which a caller that
        reads only ``total`` or ``stats`` (or never the page) need not pay for. Otherwise the
        same page as ``SearchPage(build(), total, ...)``: equal to it, the same fields,
        repr, JSON, copies and pickles (which build the results first)."""
        page = object.__new__(cls)
        d = page.__dict__
        d["total"], d["offset"], d["elapsed_ms"] = total, offset, elapsed_ms
        d["stats"] = {} if stats is None else stats
        d["_build"] = build
        return page

    def __getattr__(self, name: str) -> Any:
        # only reached for an attribute not in __dict__: a lazy page's results, not yet built
        d = self.__dict__
        if name == "results":
            build = d.get("_build")
            if build is not None:
                results = tuple(build())
                d["results"] = results  # (before the builder goes: another thread reads either)
                d.pop("_build", None)
                return results
            if "results" in d:  # built by another thread since this lookup missed
                return d["results"]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __getstate__(self) -> dict[str, Any]:
        # a lazy page's builder is a closure over the engine's arrays: copies get the results
        self.results  # noqa: B018 - builds them
        return {k: v for k, v in self.__dict__.items() if k != "_build"}


def _maker(cls):
    """A positional constructor of the frozen dataclass ``cls`` (every field given) that
    fills the instance's ``__dict__`` directly instead of one frozen ``__setattr__`` per
    field (a third of the time): an engine builds thousands of these per page. Equal to
    ``cls(*values)``. Generated from the fields, as ``dataclasses`` makes ``__init__``."""
    names = [f.name for f in fields(cls)]
    body = "".join(f"    d[{n!r}] = {n}\n" for n in names)
    src = f"def make({', '.join(names)}):\n    o = new(cls)\n    d = o.__dict__\n{body}    return o\n"
    scope = {"new": object.__new__, "cls": cls}
    exec(src, scope)  # noqa: S102 - generated from the dataclass's own field names
    return scope["make"]


#: ``ElementMatch(*values)`` and ``Result(*values)`` with every field given, made fast
make_element_match = _maker(ElementMatch)
make_result = _maker(Result)


class Searcher(Protocol):
    """Anything that answers queries: a loaded index, the oracle, a fake."""

    def info(self) -> dict[str, Any]:
        """Motions, hours, keys, alphabets, bytes per key (JSON-ready)."""
        ...

    def search(
        self,
        query: str | dict,
        *,
        limit: int = 100,
        offset: int = 0,
        time_budget_s: float | None = None,
    ) -> SearchPage:
        """Answer a query (text or its JSON tree). Raises ``keys.errors.MotionkeysError``
        subclasses for bad queries and exceeded limits."""
        ...

"""A fake ``Searcher`` for tests, demos and benchmarks of the server without a real index.

``open_fake(path)`` reads a small JSON file ``{"name": ..., "broken": false, "open_delay_s": 0}``
(a missing file or ``"broken": true`` is refused like a broken index, so reload can be tested;
``open_delay_s`` makes opening slow). Its query
"language" lets a test make one query slow, fail or crash on demand:

- ``sleep S``  sleeps S seconds, honouring the time budget (raises ``QueryTimeout``);
- ``hang S``   sleeps S seconds ignoring the budget (a runaway query);
- ``crash``    kills the worker process; ``raise`` raises a non-motionkeys bug;
- ``syntax`` / ``unknown`` raise ``QuerySyntaxError`` / ``UnknownKeyError``;
- anything else answers 1-40 deterministic results derived from the text (``results_for``),
  so a client can check every reply it gets against the same function.
"""
from __future__ import annotations

import json
import os
import time
import zlib
from pathlib import Path
from typing import Any

from index.api import SearchPage, make_result
from keys.errors import InputError, MotionkeysError

# Named like index.query.errors' classes: the protocol maps errors to codes by class name,
# so these give the same codes as the engine's without depending on its constructors.
class QuerySyntaxError(MotionkeysError):
    """Fake syntax error."""

    code = "query_syntax"


class UnknownKeyError(MotionkeysError):
    """Fake unknown key."""

    code = "unknown_key"


class QueryTimeout(MotionkeysError):
    """Fake time-budget overrun."""

    code = "query_timeout"


def write_fake(path: str | Path, name: str, broken: bool = False, open_delay_s: float = 0.0) -> Path:
    """Write the file that ``open_fake`` reads (``open_delay_s``: opening it takes that long)."""
    path = Path(path)
    path.write_text(json.dumps({"name": name, "broken": broken, "open_delay_s": open_delay_s}))
    return path


def open_fake(path: str | Path) -> "FakeSearcher":
    """Open a fake index file; refuses a missing or ``broken`` one with ``InputError``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not a fake index: {exc}") from None
    time.sleep(float(doc.get("open_delay_s", 0.0)))
    if doc.get("broken"):
        raise InputError(path, "fake index marked broken")
    return FakeSearcher(str(doc.get("name", path.stem)))


def results_for(name: str, query: str | dict, limit: int = 100, offset: int = 0) -> SearchPage:
    """The deterministic answer of a fake named ``name`` to an ordinary query."""
    text = query if isinstance(query, str) else json.dumps(query, sort_keys=True)
    total = zlib.crc32(f"{name}|{text}".encode()) % 40 + 1
    # make_result: Result(...) without a frozen __setattr__ per field: the fake's queries are
    # meant to cost nothing, so that a benchmark of the server measures the server
    results = tuple(
        make_result(i, f"{name}/m{i:03d}", i, i + 3, i * 0.5, i * 0.5 + 1.5, round(1.0 - i / (total + 1), 6), ())
        for i in range(offset, min(total, offset + limit))
    )
    return SearchPage(results, total, offset)


class FakeSearcher:
    """Implements ``index.api.Searcher``; see the module docstring for its queries."""

    def __init__(self, name: str):
        self.name = name

    def info(self) -> dict[str, Any]:
        return {"name": self.name, "fake": True, "motions": 40, "pid": os.getpid()}

    def search(self, query: str | dict, *, limit: int = 100, offset: int = 0,
               time_budget_s: float | None = None) -> SearchPage:
        t0 = time.monotonic()
        word, _, arg = query.partition(" ") if isinstance(query, str) else ("", "", "")
        if word == "sleep":
            end = t0 + float(arg)
            while time.monotonic() < end:
                if time_budget_s is not None and time.monotonic() - t0 > time_budget_s:
                    raise QueryTimeout(f"query exceeded its time budget of {time_budget_s:g} s")
                time.sleep(0.005)
        elif word == "hang":
            time.sleep(float(arg))
        elif word == "crash":
            os._exit(3)
        elif word == "raise":
            raise RuntimeError("fake bug")
        elif word == "syntax":
            raise QuerySyntaxError("fake syntax error at 1:1\n  syntax\n  ^")
        elif word == "unknown":
            raise UnknownKeyError("unknown key 'suport'; did you mean 'support'?")
        page = results_for(self.name, query, limit, offset)
        return SearchPage(page.results, page.total, offset, (time.monotonic() - t0) * 1000.0)

    def close(self) -> None:
        pass

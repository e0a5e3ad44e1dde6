"""The plain query's nodes, made with every field filled in directly (``parse._plain_query``),
are the parser's nodes: equal, hashing alike, the same repr and fields, still frozen."""
from __future__ import annotations

import dataclasses

import pytest

from index.query import ast
from index.query.parse import _Parser, _plain_query
from index.query.simplify import simplify

TEXTS = [
    "action.head: still+ moving+ still+",
    "orient.torso: (2~1)+ (5~1)+ (2~1)+",
    "closest.right_hand: _* head+ torso+ $one0 head+ _* AND action.left_arm: _* still+ @$one0 _*",
    "support: BF 3? _ LF* @#2 @0.5s OR (com_disp: 4) WITHIN 250ms",
]


def _nodes(x):
    yield x
    if dataclasses.is_dataclass(x):
        for f in dataclasses.fields(x):
            v = getattr(x, f.name)
            for w in v if isinstance(v, tuple) else (v,):
                if dataclasses.is_dataclass(w):
                    yield from _nodes(w)


@pytest.mark.parametrize("text", TEXTS)
def test_plain_nodes_are_the_parsers(text):
    fast, slow = _plain_query(text), simplify(_Parser(text).query())
    assert fast is not None
    assert fast == slow and hash(fast) == hash(slow) and repr(fast) == repr(slow)
    for a, b in zip(_nodes(fast), _nodes(slow), strict=True):
        assert type(a) is type(b) and vars(a) == vars(b)
        with pytest.raises(dataclasses.FrozenInstanceError):
            a.x = 1  # noqa: B010
    assert isinstance(fast, ast.Query)

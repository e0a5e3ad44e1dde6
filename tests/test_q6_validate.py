"""validate's short cut for flat patterns (``validate._flat_sets``: a sequence of values,
tolerances and runs of them, what perform writes) gives exactly the sets, labels and errors
of the node-by-node walk, on random patterns over categorical and numeric keys."""
from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.query import validate as V
from index.query.errors import MotionkeysError
from index.query.parse import parse_simplified
from keys.alphabet import Alphabet

ALPHABETS = {"support": Alphabet.categorical(["LF", "RF", "BF", "still"]),
             "disp": Alphabet(0.0, 8.0, 1.0)}


@st.composite
def flat_text(draw) -> str:
    key = draw(st.sampled_from(sorted(ALPHABETS)))
    out = []
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(["name", "name", "int", "int", "tol", "tol", "gap", "set", "range"]))
        if kind == "name":
            el = draw(st.sampled_from(["LF", "RF", "BF", "still", "moving"]))
        elif kind == "int":
            el = str(draw(st.integers(0, 11)))
        elif kind == "tol":
            el = f"({draw(st.integers(0, 11))}~{draw(st.integers(0, 3))})"
        elif kind == "gap":
            el = "_"
        elif kind == "set":
            el = "[LF,3]"
        else:
            el = "2..4"
        el += draw(st.sampled_from(["", "+", "+", "*", "?", "{2,3}", "{1001}", "{2,}"]))
        out.append(el)
    return f"{key}: {' '.join(out)}"


def _facts(tree, monkeypatch, flat: bool):
    with monkeypatch.context() as m:
        if not flat:
            m.setattr(V, "_flat_sets", lambda items, alphabet: None)
        try:
            facts: list = []
            V.validate(tree, ALPHABETS, facts)
        except MotionkeysError as exc:
            return type(exc).__name__, str(exc)
    return [(f.sets, f.labels, f.atom) for f in facts]


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flat_text())
def test_flat_sets_are_the_walks(monkeypatch, text):
    try:
        tree = parse_simplified(text)
    except MotionkeysError:
        return
    assert _facts(tree, monkeypatch, True) == _facts(tree, monkeypatch, False)


@pytest.mark.parametrize("text", ["support: still+ LF+ still+", "disp: (3~1)+ (5~2)+ 4"])
def test_perform_s_atoms_take_the_short_cut(text):
    tree = parse_simplified(text)
    assert V._flat_sets(tree.expr.pattern.items, ALPHABETS[tree.expr.key]) is not None

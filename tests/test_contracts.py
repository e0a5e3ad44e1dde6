import numpy as np
import pytest

from keys.alphabet import Alphabet
from keys.joints import BONES, JOINTS, MIRROR, PARENTS
from keys.motion import Motion
from keys.sequence import KeySequence


def test_joint_table_is_consistent():
    assert len(JOINTS) == 15
    assert len(BONES) == 14
    assert (MIRROR[MIRROR] == np.arange(15)).all()
    assert PARENTS[JOINTS.index("torso")] == -1


def test_motion_validates_shape():
    with pytest.raises(ValueError, match="positions must be"):
        Motion(np.zeros((3, 14, 3)), 30.0)
    m = Motion(np.zeros((30, 15, 3), dtype=np.float64), 30.0)
    assert m.positions.dtype == np.float32 and m.duration == 1.0


def test_alphabet_round_trip_and_clamp():
    a = Alphabet(0.0, 1.0, 0.25)
    assert a.size == 5
    assert a.symbols(np.array([-1.0, 0.1, 0.5, 2.0, np.nan])).tolist() == [0, 0, 2, 4, 0]
    assert Alphabet.from_json(a.to_json()) == a
    c = Alphabet.categorical(["LF", "RF"])
    assert c.label(1) == "RF" and c.size == 2


def test_key_sequence_lengths_must_agree():
    with pytest.raises(ValueError):
        KeySequence("support", [0, 1], [0.0], [1, 2])


def test_fast_makers_equal_the_dataclass_constructors():
    import dataclasses

    from index.api import ElementMatch, Result, make_element_match, make_result

    a, b = make_element_match("k", "0.1", 1, 2, 0.1, 0.2), ElementMatch("k", "0.1", 1, 2, 0.1, 0.2)
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b)
    r = make_result(3, "m", 1, 2, 0.1, 0.2, 0.5, (a,))
    assert r == Result(3, "m", 1, 2, 0.1, 0.2, 0.5, (b,)) and r.to_json() == Result(3, "m", 1, 2, 0.1, 0.2, 0.5, (b,)).to_json()
    assert dataclasses.replace(r, score=1.0).score == 1.0
    with __import__("pytest").raises(dataclasses.FrozenInstanceError):
        r.score = 2.0

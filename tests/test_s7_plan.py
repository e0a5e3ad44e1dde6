"""The plan's atom texts (capture.querybuild._atom_text) with its fast paths for single
names and tolerance bands: the same texts as every band written by _format_band."""
from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from capture.querybuild import MAX_EDITS, QueryParams, _atom_text, _format_band
from keys.alphabet import Alphabet

ALPHABETS = [Alphabet.categorical(("still", "moving")), Alphabet.categorical(("LF", "RF", "BF", "FL")),
             Alphabet(0.0, 9.0, 1.0), Alphabet(0.0, 0.0, 1.0)]


def _reference(key, lows, highs, alphabet, tol, params, still_mirror, label):
    """``_atom_text`` as it was written before its fast paths: every band by ``_format_band``."""
    runs = [_format_band(lo, hi, alphabet, tol) for lo, hi in zip(lows, highs)]
    if still_mirror is not None:
        runs[len(runs) // 2] += f" ${label}"
    body = " ".join(runs)
    k = min(int(math.floor(params.edits * len(runs))), MAX_EDITS, len(runs) - 1)
    if params.open_ends or params.combine == "soft" or still_mirror is not None:
        body = f"_* {body} _*"
    atom = f"{key}: {body}" + (f" ~{k}" if k > 0 else "")
    if still_mirror is not None:
        atom += f" AND {still_mirror}: _* still+ @${label} _*"
    return atom


@settings(max_examples=300, deadline=None, derandomize=True)
@given(which=st.integers(0, len(ALPHABETS) - 1), bands=st.lists(st.tuples(st.integers(-1, 10), st.integers(0, 3)),
                                                                 min_size=1, max_size=4),
       tol=st.integers(0, 2), edits=st.sampled_from([0.0, 0.3, 0.5, 1.0]), open_ends=st.booleans(),
       mirror=st.sampled_from([None, "action.left_arm"]))
def test_atom_text_equals_every_band_formatted(which, bands, tol, edits, open_ends, mirror):
    alphabet = ALPHABETS[which]
    top = (len(alphabet.names) if alphabet.names is not None else alphabet.size) - 1
    lows = [min(lo, top) for lo, _ in bands]
    highs = [min(lo + w, top) if lo >= 0 else lo for lo, w in bands]
    t = 0 if alphabet.names is not None else tol
    p = QueryParams(tolerance=tol, edits=edits, open_ends=open_ends)
    assert _atom_text("k.x", lows, highs, alphabet, t, p, mirror, "one1") == \
        _reference("k.x", lows, highs, alphabet, t, p, mirror, "one1")


@settings(max_examples=100, deadline=None, derandomize=True)
@given(lengths=st.lists(st.integers(0, 40), min_size=1, max_size=70), seed=st.integers(0, 2 ** 16))
def test_pack_symbols_offsets_are_the_running_sum(lengths, seed):
    import itertools

    import numpy as np

    from capture.querybuild import pack_symbols
    from keys.sequence import KeySequence

    rng = np.random.default_rng(seed)
    seqs = {f"k{i}": KeySequence(f"k{i}", np.arange(n), np.arange(n) / 30.0, rng.integers(0, 9, n).astype(np.int16))
            for i, n in enumerate(lengths)}
    symbols, offsets = pack_symbols(seqs)
    assert offsets.dtype == np.int64 and offsets.tolist() == list(itertools.accumulate(lengths, initial=0))
    assert symbols.dtype == np.int16 and symbols.tolist() == [x for q in seqs.values() for x in q.symbols.tolist()]

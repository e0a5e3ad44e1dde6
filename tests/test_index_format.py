"""The on-disk index: round trip, refusals with evidence, verify, atomic replace, golden."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from index.build import build_index
from index.engine import open_index
from index.format import FORMAT_VERSION, IndexFormatError, read_index, verify_index
from keys.errors import MotionkeysError

_spec = importlib.util.spec_from_file_location("make_golden", Path(__file__).parent / "golden" / "make_golden.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)


@pytest.fixture
def db():
    return golden.synthetic_database(3, motions=15)


@pytest.fixture
def idx(tmp_path, db):
    return build_index(db, golden.ALPHABETS, tmp_path / "idx")


def test_round_trip_gives_back_every_sequence(idx, db):
    ix = open_index(idx)
    assert ix.info()["motions"] == len(db)
    for i, mk in enumerate(db):
        got = ix.motion_keys(i)
        assert got.name == mk.name and got.source == mk.source and got.duration == mk.duration
        assert got.sequences == mk.sequences
    assert ix.alphabets == golden.ALPHABETS


def test_arrays_are_memory_mapped(idx):
    files = read_index(idx)
    assert isinstance(files.times, np.memmap)
    assert all(isinstance(k.suffix.sa, np.memmap) for k in files.keys.values())


def test_info_reports_hours_keys_and_bytes(idx, db):
    info = open_index(idx).info()
    assert info["hours"] == pytest.approx(sum(m.duration for m in db) / 3600)
    assert [k["name"] for k in info["keys"]] == list(golden.ALPHABETS)
    assert [k["alphabet_size"] for k in info["keys"]] == [a.size for a in golden.ALPHABETS.values()]
    assert all(k["bytes"] > 0 for k in info["keys"])
    assert info["bytes"] == sum(p.stat().st_size for p in idx.iterdir() if p.suffix == ".npy")


def test_newer_format_is_refused_naming_both_versions(idx):
    m = json.loads((idx / "manifest.json").read_text())
    m["format_version"] = FORMAT_VERSION + 2
    (idx / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(IndexFormatError, match=f"index is format v{FORMAT_VERSION + 2}, this motionkeys reads v{FORMAT_VERSION}"):
        open_index(idx)


def test_not_an_index_is_refused(tmp_path):
    with pytest.raises(IndexFormatError, match="not a motionkeys index"):
        open_index(tmp_path)
    (tmp_path / "manifest.json").write_text('{"magic": "zoekt"}')
    with pytest.raises(IndexFormatError, match="magic is 'zoekt', want 'motionkeys-index'"):
        open_index(tmp_path)
    (tmp_path / "manifest.json").write_text("{broken")
    with pytest.raises(IndexFormatError, match="unreadable manifest"):
        open_index(tmp_path)


def test_array_of_wrong_shape_is_refused(idx):
    np.save(idx / "key001.sa.npy", np.zeros(3, dtype=np.int32))
    with pytest.raises(IndexFormatError, match=r"key001.sa.npy: array is <i4\[3\], manifest says"):
        open_index(idx)


def test_verify_passes_a_sound_index_and_finds_a_flipped_byte(idx):
    assert verify_index(idx) == []
    f = idx / "key000.symbols.npy"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 1
    f.write_bytes(bytes(raw))
    problems = verify_index(idx)
    assert any("key000.symbols.npy: sha256 is" in p for p in problems)


def test_verify_finds_structural_damage_even_with_matching_checksum(idx):
    files = read_index(idx, mmap=False)
    sa = np.array(files.keys["support"].suffix.sa)
    sa[[0, -1]] = sa[[-1, 0]]
    np.save(idx / "key000.sa.npy", sa)
    m = json.loads((idx / "manifest.json").read_text())
    from index.format import _sha256
    m["arrays"]["key000.sa.npy"]["sha256"] = _sha256(idx / "key000.sa.npy")
    (idx / "manifest.json").write_text(json.dumps(m))
    assert any("not sorted" in p for p in verify_index(idx))


def test_rebuild_replaces_the_index_atomically(tmp_path, idx, db):
    first = open_index(idx)
    build_index(db[:5], golden.ALPHABETS, idx)
    assert open_index(idx).info()["motions"] == 5
    assert first.info()["motions"] == len(db)  # the old mapping stays readable
    assert first.motion_keys(len(db) - 1).sequences == db[-1].sequences
    assert [p.name for p in tmp_path.iterdir()] == ["idx"]  # no temp dirs left behind


def test_refuses_to_replace_a_directory_that_is_not_an_index(tmp_path, db):
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.jpg").write_bytes(b"x")
    with pytest.raises(MotionkeysError, match="not a motionkeys index; refusing"):
        build_index(db, golden.ALPHABETS, tmp_path / "photos")
    assert (tmp_path / "photos" / "a.jpg").read_bytes() == b"x"


def test_bad_input_to_the_builder_names_the_motion(tmp_path, db):
    from keys.sequence import KeySequence, MotionKeys

    mk = db[2]
    seqs = dict(mk.sequences)
    s = seqs["support"]
    seqs["support"] = KeySequence("support", s.frames, s.times, np.full(len(s), 40, dtype=np.int16))
    bad = db[:2] + [MotionKeys(mk.name, mk.duration, mk.fps, seqs)]
    with pytest.raises(MotionkeysError, match=f"motion 2 \\({mk.name}\\), key support: symbol 40 outside"):
        build_index(bad, golden.ALPHABETS, tmp_path / "x")
    with pytest.raises(MotionkeysError, match="no sequence for key"):
        build_index(db, {**golden.ALPHABETS, "extra": golden.ALPHABETS["com_disp"]}, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_golden_index_loads_and_holds_its_database():
    path = Path(__file__).parent / "golden" / "v1"
    assert verify_index(path) == []
    ix = open_index(path)
    want = golden.synthetic_database(7)
    assert ix.info()["motions"] == len(want)
    for i, mk in enumerate(want):
        assert ix.motion_keys(i).sequences == mk.sequences


def test_cli_info_and_verify(idx, capsys):
    from server.cli import main

    assert main(["index", "info", str(idx), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["motions"] == 15 and len(info["keys"]) == 3
    assert main(["index", "verify", str(idx)]) == 0
    assert capsys.readouterr().out.strip().endswith(": ok")
    f = idx / "times.npy"
    f.write_bytes(f.read_bytes()[:-8] + b"\0" * 8)
    assert main(["index", "verify", str(idx)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("motionkeys: error: ") and "times.npy: sha256 is" in err
    assert main(["index", "info", str(idx / "nope")]) == 2
    assert "not a motionkeys index (does not exist)" in capsys.readouterr().err


def test_build_from_files_skips_unreadable_files(shared_data, tmp_path):
    import shutil

    from index.build import build_from_files

    src = tmp_path / "src"
    src.mkdir()
    for f in sorted((shared_data / "bandai1").rglob("*.bvh"))[:4]:
        shutil.copy(f, src / f.name)
    (src / "broken.bvh").write_text("HIERARCHY\nROOT x {\n")
    path, skipped = build_from_files([src], tmp_path / "idx", keys=["support", "com"], jobs=2)
    assert [Path(p).name for p, _ in skipped] == ["broken.bvh"]
    info = open_index(path).info()
    assert info["motions"] == 4 and [k["name"] for k in info["keys"]] == ["support", "com"]
    assert info["keys"][0]["meaning"]  # meanings come from the key registry
    assert verify_index(path) == []
    with pytest.raises(MotionkeysError, match="unknown key"):
        build_from_files([src], tmp_path / "idx2", keys=["nope"], jobs=1)


def test_cli_build_shows_progress_and_writes_an_index(shared_data, tmp_path, capsys, caplog):
    import logging

    from server.cli import main

    files = sorted((shared_data / "bandai1").rglob("*.bvh"))[:3]
    with caplog.at_level(logging.INFO, logger="index.build"):
        rc = main(["index", "build", *map(str, files), "--out", str(tmp_path / "idx"), "--keys", "support,com",
                   "--jobs", "1"])
    assert rc == 0
    assert "3 motions" in capsys.readouterr().out
    assert any("3/3 files" in r.getMessage() and "left" in r.getMessage() for r in caplog.records)
    assert main(["index", "build", str(files[0]), "--out", str(tmp_path / "x"), "--keys", "nope"]) == 2
    assert "unknown key(s) nope" in capsys.readouterr().err
    assert main(["index", "build", str(tmp_path / "missing.bvh"), "--out", str(tmp_path / "y")]) == 2
    assert "no such file or folder" in capsys.readouterr().err


@pytest.mark.parametrize("raw", [b'{"magic": ', b'\xff\xfe{}', b'[1, 2'])
def test_a_manifest_that_is_not_json_is_unreadable(tmp_path, raw):
    (tmp_path / "manifest.json").write_bytes(raw)
    with pytest.raises(IndexFormatError, match="unreadable manifest"):
        read_index(tmp_path)


def test_distinct_names_tell_files_with_one_stem_apart():
    from index.build import distinct_names

    paths = ["/db/s01/walk.bvh", "/db/s02/walk.bvh", "/db/s01/run.bvh", "/x/a/b/jump.bvh", "/y/a/b/jump.bvh"]
    names = ["walk", "walk", "run", "jump", "jump"]
    assert distinct_names(names, paths) == ["s01/walk", "s02/walk", "run", "x/a/b/jump", "y/a/b/jump"]
    assert distinct_names(["a", "b"], ["/p/a.bvh", "/p/b.bvh"]) == ["a", "b"]  # unique names stay
    assert distinct_names(["a", "a"], ["/p/a.bvh", "/p/a.bvh"]) == ["a#0", "a#1"]  # one file twice
    got = distinct_names(["w", "w", "w"], ["/d/1/w.bvh", "/d/2/w.bvh", "/e/1/w.bvh"])
    assert len(set(got)) == 3 and all(g.endswith("/w") for g in got)


def test_build_from_files_names_files_with_one_stem_by_their_folders(shared_data, tmp_path):
    import shutil

    from index.build import build_from_files

    clip = sorted((shared_data / "bandai1").rglob("*.bvh"))[0]
    for sub in ("take1", "take2"):
        (tmp_path / "src" / sub).mkdir(parents=True)
        shutil.copy(clip, tmp_path / "src" / sub / clip.name)
    path, skipped = build_from_files([tmp_path / "src"], tmp_path / "idx", keys=["support"], jobs=1, noise=False)
    assert skipped == []
    names = sorted(m["name"] for m in open_index(path).files.manifest["motions"])
    assert names == [f"take1/{clip.stem}", f"take2/{clip.stem}"]


@pytest.mark.parametrize("array, needle", [
    ("sa", "suffix array points outside"),
    ("sa_motion", "suffix motions point outside"),
    ("lcp", "LCP entries outside"),
])
def test_a_damaged_array_is_refused_before_any_query_reads_it(idx, tmp_path, array, needle):
    """The compiled loops do not check bounds: an array pointing outside what it indexes is one
    clear error naming the key (on its first query, and at warm-up), never a crash."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(idx, bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    key = manifest["keys"][0]
    a = np.load(bad / f"{key['prefix']}.{array}.npy", mmap_mode="r+")
    a[len(a) // 2] = np.iinfo(a.dtype).max  # far outside what it indexes, whatever the dtype
    a.flush()
    del a
    ix = open_index(bad)
    with pytest.raises(IndexFormatError, match=f"key {key['name']}: {needle}"):
        ix.search(f"{key['name']}: _* {_value(key)} _*")
    with pytest.raises(IndexFormatError, match=needle):
        open_index(bad).warm(freeze=False)
    assert any(needle.split()[0].lower() in p.lower() for p in verify_index(bad))
    ix.close()


def _value(key_entry) -> str:
    """A value of the key's alphabet, written as a query would."""
    from keys.alphabet import Alphabet

    alph = Alphabet.from_json(key_entry["alphabet"])
    return alph.names[0] if alph.names is not None else "0"

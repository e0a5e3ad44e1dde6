"""Retrieval quality on labelled data: query by example on Bandai-Namco dataset-1 (issue 5).

For every clip, queries built from it by ``capture.querybuild`` + ``capture.keyselect`` (one
query text, or the fused search ``motionkeys perform`` runs) run against ONE index of all 174 clips; the query
clip itself is dropped from its own result list (leave-one-out by exclusion at scoring time,
so one index serves every query). Ranked results are scored by content label: mean average
precision, precision at 1/5/10, share of queries with no result, per-content figures and a
top-1 confusion table. Side by side, the same (trimmed) clips are searched with subsequence
DTW (dtaidistance) over body-normalised joint positions; its figures and the ratio of times
are printed. Then every query is repeated as a simulated live performance (capture.simulate:
30 Hz, noise) through the streaming extractor, and automatic key selection is compared with
fixed key sets (the best single keys and a greedy best set chosen on these very labels).

    python benchmarks/quality.py                   # everything (a few minutes on 2 cores)
    python benchmarks/quality.py --no-dtw --no-live --no-fixed --no-soft   # motion keys only (~20 s)
    python benchmarks/quality.py --scale 10,30,100  # + fused search vs DTW on a replicated database

The index is built as ``motionkeys index build`` builds it, with the sensor-noise sensitivity
measured on the database's own clips in its manifest (``--noise``), and every method uses the
statistics the index reports. Motion-key scores tie often; the fused search breaks ties by
label-free criteria (``index.fuse.fuse_results``: atoms matched, shorter motion, matched
keyframes) and what is still tied by motion id (file name), as the engine breaks its own ties,
so every figure is also printed averaged over random orders of the motions left tied
(``--tie-orders``).

Loaded motions are cached as .npz in a temp dir (--cache), never in the repo.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from capture.denoise import DenoiseParams  # noqa: E402
from capture.keyselect import KeyStats, select_keys  # noqa: E402
from capture.querybuild import QueryParams, active_span, build_query  # noqa: E402
from keys.errors import MotionkeysError  # noqa: E402
from keys.joints import JOINT_INDEX  # noqa: E402
from keys.motion import Motion  # noqa: E402

log = logging.getLogger("quality")
#: perform's capture-side denoising (capture.perform.DEFAULT_DENOISE)
DEFAULT_DENOISE = DenoiseParams()
DATA = ROOT.parent / "shared" / "data" / "bandai1"


# ----------------------------------------------------------------------------- data

@dataclass(frozen=True)
class Clip:
    name: str
    label: int
    motion: Motion


def load_clips(data: Path, cache: Path) -> tuple[list[Clip], list[str]]:
    """Every BVH of ``data/bvh`` with its content label; motions cached as npz in ``cache``."""
    from keys.io import load_motion

    labels = [ln.strip().removeprefix("dataset-1_") for ln in (data / "content_label.txt").read_text().splitlines() if ln.strip()]
    cache.mkdir(parents=True, exist_ok=True)
    clips = []
    for bvh in sorted((data / "bvh").glob("*.bvh")):
        label = int(json.loads(bvh.with_suffix(".json").read_text())["content"])
        npz = cache / (bvh.stem + ".npz")
        if npz.exists() and npz.stat().st_mtime >= bvh.stat().st_mtime:
            with np.load(npz) as z:
                motion = Motion(z["positions"], float(z["fps"]), bvh.stem)
        else:
            motion = load_motion(bvh)
            np.savez(npz, positions=motion.positions, fps=motion.fps)
        clips.append(Clip(bvh.stem, label, motion))
    return clips, labels


def extract_all(motions: list[Motion]):
    """(registry, alphabets, [MotionKeys]) with the database's own vocabulary when
    ``keys.vocabulary`` is there (else the registry's default alphabets)."""
    from keys import extract as kx
    from keys.registry import default_registry
    from keys.sequence import MotionKeys

    registry = default_registry()
    raw = [kx.extract_values(m, registry) for m in motions]
    try:
        from keys.vocabulary import build_alphabets

        alphabets = build_alphabets([v for _, _, v in raw], registry)
    except ImportError:
        log.warning("keys.vocabulary not available: using the registry's default alphabets")
        alphabets = registry.alphabets()
    mks = [MotionKeys(m.name, m.duration, 30.0, kx.symbolise(f, t, v, alphabets), m.name)
           for m, (f, t, v) in zip(motions, raw)]
    return registry, alphabets, mks


def open_searcher(motion_keys, alphabets, workdir: Path, key_noise=None):
    """The engine when it is there (built into ``workdir``, with the build-time noise
    sensitivity ``key_noise`` in its manifest when given, and warmed as a server warms it),
    else the brute-force oracle."""
    try:
        from index.build import build_index
        from index.engine import open_index

        path = workdir / "bandai.idx"
        build_index(motion_keys, alphabets, path, key_noise=key_noise)
        index = open_index(path)
        # as a server does at load (per key: its arrays' bounds check, run starts, page reads;
        # the compiled loops' first load), so that no timed query pays a once-per-process cost
        index.warm()
        return index, "index.engine"
    except ImportError as exc:
        log.warning("index.engine not available (%s): using index.oracle.Oracle", exc)
    from index.oracle import Oracle

    return Oracle(motion_keys, alphabets), "index.oracle.Oracle"


# ----------------------------------------------------------------------------- scoring

def average_precision(ranked_labels: list[int], label: int, relevant: int) -> float:
    """AP of one ranked list; relevant items never retrieved count as precision 0."""
    if relevant == 0:
        return float("nan")
    hits, total = 0, 0.0
    for i, lab in enumerate(ranked_labels, 1):
        if lab == label:
            hits += 1
            total += hits / i
    return total / relevant


def precision_at(ranked_labels: list[int], label: int, k: int) -> float:
    """Share of the first ``k`` slots holding the label (missing results count as misses)."""
    return sum(1 for lab in ranked_labels[:k] if lab == label) / k


@dataclass
class Run:
    """One method's ranked motion ids per query (self excluded) and time per query (s);
    ``scores``: per query, what ranked each motion: its score, or for the fused search the
    fusion's whole rank key (``index.fuse``: score, atoms matched, length, matched keyframes),
    so that equal entries are exactly the ties left to motion id (empty = no ties to consider)."""

    name: str
    ranked: list[list[int]]
    seconds: list[float]
    scores: list[list[float]] = field(default_factory=list)


def ranked_motions(results, self_id: int) -> list[int]:
    """Motion ids in rank order, each motion once (its best-ranked match), without ``self_id``."""
    return ranked_scored(results, self_id)[0]


def ranked_scored(results, self_id: int, rank_keys=None) -> tuple[list[int], list]:
    """:func:`ranked_motions` and what ranked each motion (of its best-ranked match): its
    score, or its entry of ``rank_keys`` (one per result, e.g. a fused page's
    ``stats["rank_keys"]``) when given."""
    seen, out, scores = {self_id}, [], []
    for i, r in enumerate(results):
        if r.motion_id not in seen:
            seen.add(r.motion_id)
            out.append(r.motion_id)
            scores.append(tuple(rank_keys[i]) if rank_keys is not None else round(float(r.score), 6))
    return out, scores


def page_rank_keys(page):
    """The fused page's ``stats["rank_keys"]`` (index.fuse), or None (a page without them)."""
    keys = getattr(page, "stats", {}).get("rank_keys")
    return keys if keys is not None and len(keys) == len(page.results) else None


def shuffle_ties(run: Run, seed: int) -> Run:
    """``run`` with each stretch of consecutive motions that have equal ``scores`` entries
    (ties left to motion id) put in a random order.

    Motion keys' scores tie often (every motion holding an atom's pattern exactly scores 1
    on it); the engine breaks the ties by motion id, the fusion by label-free criteria
    (atoms matched, length, matched keyframes) and then by motion id, i.e. by file name: on
    Bandai the walk-left clips come before the walk-right ones and every walk after the runs,
    which flatters or hurts a content by where its files sort. Averaging the figures over a
    few random orders of what is still tied measures the ranking itself. DTW's distances do
    not tie."""
    if not run.scores:
        return run
    rng = np.random.default_rng(seed)
    ranked = []
    for ids, scores in zip(run.ranked, run.scores):
        keys = rng.random(len(ids))
        group = np.cumsum([i == 0 or scores[i] != scores[i - 1] for i in range(len(ids))])
        order = sorted(range(len(ids)), key=lambda i: (group[i], keys[i]))
        ranked.append([ids[i] for i in order])
    return Run(run.name, ranked, run.seconds, run.scores)


def summarise(run: Run, labels: np.ndarray, queries: list[int]) -> dict:
    counts = np.bincount(labels, minlength=labels.max() + 1)
    per = {"ap": [], "p1": [], "p5": [], "p10": [], "empty": [], "label": []}
    for q, ranked in zip(queries, run.ranked):
        lab = int(labels[q])
        rl = [int(labels[m]) for m in ranked]
        per["ap"].append(average_precision(rl, lab, int(counts[lab]) - 1))
        per["p1"].append(precision_at(rl, lab, 1))
        per["p5"].append(precision_at(rl, lab, 5))
        per["p10"].append(precision_at(rl, lab, 10))
        per["empty"].append(float(len(ranked) == 0))
        per["label"].append(lab)
    arr = {k: np.asarray(v, dtype=float) for k, v in per.items()}
    return {
        "mAP": float(np.nanmean(arr["ap"])), "P@1": float(arr["p1"].mean()),
        "P@5": float(arr["p5"].mean()), "P@10": float(arr["p10"].mean()),
        "empty": float(arr["empty"].mean()),
        "ms/query": 1000 * float(np.median(run.seconds)) if run.seconds else float("nan"),
        "per": arr,
    }


def tied_at(run: Run, k: int) -> float:
    """Share of queries whose k-th and (k+1)-th ranked motions have the same score (so the
    top-k depends on how ties are broken)."""
    if not run.scores:
        return 0.0
    return float(np.mean([len(sc) > k and sc[k - 1] == sc[k] for sc in run.scores]))


def confusion(run: Run, labels: np.ndarray, queries: list[int], n_labels: int) -> np.ndarray:
    """[query label, label of the top-1 result]; column ``n_labels`` = no result."""
    m = np.zeros((n_labels, n_labels + 1), dtype=int)
    for q, ranked in zip(queries, run.ranked):
        m[labels[q], labels[ranked[0]] if ranked else n_labels] += 1
    return m


def pair_confusion(run: Run, labels: np.ndarray, queries: list[int], a: int, b: int, k: int = 5) -> float:
    """Share of the top-``k`` results of a- and b-queries that carry the other label."""
    wrong, slots = 0, 0
    for q, ranked in zip(queries, run.ranked):
        if labels[q] in (a, b):
            other = b if labels[q] == a else a
            wrong += sum(1 for m in ranked[:k] if labels[m] == other)
            slots += k
    return wrong / slots if slots else float("nan")


# ----------------------------------------------------------------------------- motion keys

def run_keys(name, searcher, sequences_per_query, alphabets, queries, *, keys, params, stats, limit):
    """Build each query with the perform code and search; ``keys`` None = automatic."""
    ranked, seconds, texts, failures, scores = [], [], [], 0, []
    for q, seqs in zip(queries, sequences_per_query):
        try:
            text = build_query(seqs, keys, alphabets, params=params, stats=stats)
        except MotionkeysError as exc:
            log.debug("query %d: no query (%s)", q, exc)
            ranked.append([])
            scores.append([])
            seconds.append(0.0)
            texts.append("")
            failures += 1
            continue
        t0 = time.perf_counter()
        try:
            page = searcher.search(text, limit=limit)
            results = page.results
        except MotionkeysError as exc:
            log.warning("query %d failed: %s: %s", q, exc, text[:200])
            results = ()
            failures += 1
        seconds.append(time.perf_counter() - t0)
        ids, sc = ranked_scored(results, q)
        ranked.append(ids)
        scores.append(sc)
        texts.append(text)
    run = Run(name, ranked, seconds, scores)
    run.texts = texts  # type: ignore[attr-defined]
    run.failures = failures  # type: ignore[attr-defined]
    return run


# ----------------------------------------------------------------------------- DTW baseline

def normalised_features(positions: np.ndarray, fps: float, step: int, with_velocity: bool) -> np.ndarray:
    """Per frame (every ``step``-th): joint positions relative to the torso, rotated into the
    body's facing frame (yaw from the hip and shoulder lines) and divided by body size (the
    mean head-to-foot chain of bone lengths), flattened to ``[frames, 45]``; optionally with
    the torso's velocity in the facing frame (body sizes per second), ``[frames, 48]``."""
    p = positions.astype(np.float64)
    J = JOINT_INDEX
    chain = [("head", "neck"), ("neck", "torso"), ("torso", "left_hip"), ("left_hip", "left_knee"), ("left_knee", "left_foot")]
    size = float(np.mean(sum(np.linalg.norm(p[:, J[a]] - p[:, J[b]], axis=-1) for a, b in chain)))
    across = (p[:, J["left_hip"]] - p[:, J["right_hip"]]) + (p[:, J["left_shoulder"]] - p[:, J["right_shoulder"]])
    yaw = np.arctan2(across[:, 2], across[:, 0])  # angle of the body's left-right axis in xz
    c, s = np.cos(yaw), np.sin(yaw)
    root = p[:, J["torso"]]
    rel = p - root[:, None, :]

    def to_facing(v: np.ndarray) -> np.ndarray:  # rotate about y by -yaw, broadcasting over joints
        cc, ss = (c, s) if v.ndim == 2 else (c[:, None], s[:, None])
        x, z = v[..., 0], v[..., 2]
        return np.stack([cc * x + ss * z, v[..., 1], -ss * x + cc * z], axis=-1)

    feats = to_facing(rel).reshape(len(p), -1) / size
    if with_velocity:
        vel = np.gradient(root, axis=0) * fps / size
        feats = np.concatenate([feats, to_facing(vel)], axis=1)
    return np.ascontiguousarray(feats[::step])


def dtw_span(sequences, stillness: float, step: int) -> tuple[int, int]:
    """The query clip's DTW frames (every ``step``-th) over its active span: the stillness at
    both ends trimmed as the motion-key query trims it (``capture.querybuild.active_span``)."""
    a, b = active_span(sequences, stillness)
    frames = next(iter(sequences.values())).frames
    return (int(frames[a]) // step, int(frames[b]) // step) if b >= a else (0, 10**9)


def run_dtw(name, features: list[np.ndarray], sequences: list, queries: list[int], *, stillness: float,
            step: int, repeats: int = 1) -> Run:
    """Subsequence DTW of each (trimmed) query clip against every other whole clip; rank by
    the best matching-function value (DTW distance per query frame). Timed as the fused
    search is, from the clip's per-frame data (its features here, its key sequences there;
    both computed as frames arrive on the live path) to the ranked list: the trimming to the
    active span (:func:`dtw_span`), every alignment, and the ranking; the fastest of
    ``repeats`` runs per query counts (as for the fused search)."""
    from dtaidistance.subsequence.dtw import subsequence_alignment

    ranked, seconds = [], []
    for q in queries:
        best = float("inf")
        for _ in range(max(repeats, 1)):
            t0 = time.perf_counter()
            a, b = dtw_span(sequences[q], stillness, step)
            query = features[q][a:b + 1]
            dist = np.full(len(features), np.inf)
            for m, series in enumerate(features):
                if m == q:
                    continue
                sa = subsequence_alignment(query, series, use_c=True)
                dist[m] = float(np.min(sa.matching_function()))
            order = np.argsort(dist, kind="stable")
            ids = [int(m) for m in order if m != q and np.isfinite(dist[m])]
            best = min(best, time.perf_counter() - t0)
        seconds.append(best)
        ranked.append(ids)
    return Run(name, ranked, seconds)


# ----------------------------------------------------------------------------- live simulation

def live_track(motion: Motion, seed: int):
    """The clip as the simulated sensor sees it (capture.simulate: 30 Hz, camera frame, noise)."""
    from capture.simulate import simulate

    return simulate(motion, seed=seed)


def run_perform_live(name, searcher, alphabets, clips, queries, *, limit, tolerance, edits, stats=None,
                     page_fusion=False) -> Run:
    """Every query clip through ``capture.perform.Performer`` exactly as ``motionkeys perform``
    runs it: simulated sensor frames -> cleaning -> start/end detection -> streaming extractor
    -> automatic keys (with ``stats``, the index's statistics) -> one query per key, results
    fused per motion in process as the server's ``fuse`` op does (``index.fuse.fuse_search``;
    ``page_fusion``: each atom's page searched and fused by ``capture.querybuild.search_atoms``).
    A clip the segmenter splits into several performances is scored by its longest one; a clip
    with none counts as no result."""
    from capture.perform import Performer
    from capture.wire import PoseFrame

    from index.fuse import fuse_search

    ranked, seconds, splits, none, scores = [], [], 0, 0, []
    for q in queries:
        track = live_track(clips[q].motion, seed=q)
        world = track.world_positions()
        t = (track.timestamps_us - track.timestamps_us[0]) / 1e6
        floor = tuple(float(x) for x in track.floor)
        frames = [PoseFrame(seq=int(track.seq[i]), t=float(t[i]), user=track.user, positions=world[i],
                            confidence=track.confidence[i], floor=floor, floor_confidence=1.0)
                  for i in range(track.num_frames)]

        def query_fn(text: str, lim: int):
            try:
                return searcher.search(text, limit=lim)
            except MotionkeysError as exc:
                log.debug("live query %d failed: %s", q, exc)
                return None

        def fuse_fn(atoms, *, limit, atom_limit, length_alpha):
            # in process as the server's ``fuse`` op runs it (index.fuse.fuse_search), with the
            # whole ranking beside perform's page (scored as run_fused scores it)
            try:
                return fuse_search(searcher, atoms, limit=limit, atom_limit=atom_limit,
                                   keyframes=None if length_alpha is None else stats.keyframes, ranking=True)
            except MotionkeysError as exc:
                log.debug("live query %d failed: %s", q, exc)
                return None

        forget_queries(searcher)  # cold, as run_fused
        performer = Performer(alphabets, query_fn, tolerance=tolerance, edits=edits, stats=stats,
                              limit=limit if page_fusion else PERFORM_PAGE, fuse_fn=None if page_fusion else fuse_fn)
        done = [r for r in performer.run(frames) if r.page is not None]
        splits += len(done) > 1
        if not done:
            none += 1
            ranked.append([])
            scores.append([])
            seconds.append(0.0)
            continue
        best = max(range(len(done)), key=lambda i: done[i].frames)
        ids, sc = ranked_from_page(done[best].page, q, limit)
        ranked.append(ids)
        scores.append(sc)
        seconds.append(done[best].timings.get("query_ms", 0.0) / 1000)
    run = Run(name, ranked, seconds, scores)
    run.note = f"{splits} clips split into several performances, {none} gave none"  # type: ignore[attr-defined]
    return run


def live_sequences(motion: Motion, registry, alphabets, seed: int, denoise=DEFAULT_DENOISE):
    """Key sequences of the whole simulated clip through perform's denoising (``capture.denoise``;
    none with ``denoise=None``) and the streaming extractor (no start/end detection):
    isolates what sensor noise costs."""
    from capture.denoise import denoise as denoise_pose
    from keys.stream import StreamingExtractor

    track = live_track(motion, seed)
    world, conf = track.world_positions(), track.confidence
    if denoise is not None:
        world, conf = denoise_pose(world, conf, denoise)
    ex = StreamingExtractor(registry, alphabets, fps=30.0)
    for i in range(len(world)):
        ex.push(world[i], i / 30.0, conf[i])
    ex.finish()
    return ex.sequences()


#: the results ``motionkeys perform`` prints per performance (its ``--limit``): the fused
#: search builds this page of ``Result``s; the ranking beyond it is scored as arrays
PERFORM_PAGE = 10


def forget_queries(searcher) -> None:
    """Empty the engine's per-process memo of compiled queries and factor lookups
    (``index.engine.Index._compiled`` and ``IndexSource._cache``; the oracle has none), so
    that a timed query compiles and looks up its atoms as a new performance's would: the
    171 queries' 398 atoms are only 143 different texts, and DTW keeps nothing between
    queries. Reaches into the engine's private attributes: measurement only. (Not emptied: a
    key's memo of trie ranges for chain anchors, a closure inside ``IndexSource.run_arrays``, used
    only from ``index.query.chain.ANCHOR_MIN_RUNS`` runs of candidate motions.)"""
    compiled = getattr(searcher, "_compiled", None)
    source = getattr(searcher, "source", None)
    if compiled is None and type(searcher).__name__ == "Index":
        log.warning("index.engine.Index has no _compiled memo any more: cold timings are not cold")
    if compiled is not None:
        compiled.clear()
    cache = getattr(source, "_cache", None)
    if cache is not None:
        cache.clear()
        source._cache_bytes = 0


def ranked_from_page(page, self_id: int, limit: int) -> tuple[list[int], list]:
    """A fused page's ranked motion ids without ``self_id`` (at most ``limit``) and their rank
    keys: from its whole ranking (``stats["ranking"]``, ``index.fuse.fuse_search(ranking=True)``)
    when it has one, else from its results."""
    ranking = page.stats.get("ranking") if page is not None else None
    if ranking is None:
        return ranked_scored(page.results if page is not None else (), self_id,
                             page_rank_keys(page) if page is not None else None)
    n = limit + 1  # one more: the query itself may be among them
    lengths = [None if k < 0 else k for k in ranking["length"][:n].tolist()]
    keys = list(zip(ranking["score"][:n].tolist(), ranking["hits"][:n].tolist(), lengths,
                    ranking["covered"][:n].tolist()))
    ids, scores = [], []
    for m, k in zip(ranking["motion"][:n].tolist(), keys):
        if m != self_id and len(ids) < limit:
            ids.append(m)
            scores.append(k)
    return ids, scores


def run_fused(name, searcher, sequences_per_query, alphabets, queries, *, n_keys, params, stats, limit,
              keys=None, page_fusion=False, page=PERFORM_PAGE, cold=True, repeats=1) -> Run:
    """The fused search ``motionkeys perform`` runs, timed from the query clip's key sequences
    to the ranked list: ``capture.querybuild.plan_performance`` (perform's own call: key
    selection when ``keys`` is None, the atoms) and ``index.fuse.fuse_search`` in process as
    the server's ``fuse`` op runs it, with perform's page of ``page`` ``Result``s and the
    whole ranking as arrays (``ranking=True``), of which the first ``limit`` motions are
    scored. ``cold``: the engine's memo of compiled queries is emptied before each query
    (:func:`forget_queries`, outside the timing). ``page_fusion``: each atom's page of up to
    10000 results fused, and ``limit`` results built (the path before per-motion best
    matches). The fastest of ``repeats`` runs per query counts (each cold when ``cold``: the
    machine is shared, and the fastest run is the one the others disturbed least). The run's
    ``split`` holds per query (plan, engine, rest, page) of that run in seconds: key selection
    and atom texts, the searcher's own time over the atoms, the fusion (the ranking; the
    per-motion path makes the page's ``Result``s when first read, ``SearchPage.lazy``), and,
    outside the timing, reading that page as perform does when it prints it (each atom's rows
    of the page as fields, their element paths already under the atom, ``MotionBest.fields``,
    and one ``Result`` per motion)."""
    from capture.querybuild import plan_performance
    from index.fuse import fuse_search

    keyframes = None if stats is None else stats.keyframes
    ranked, seconds, scores, split = [], [], [], []
    for q, seqs in zip(queries, sequences_per_query):
        fastest = None
        for _ in range(max(repeats, 1)):
            if cold:
                forget_queries(searcher)
            t0 = time.perf_counter()
            got = None
            engine_s, t1 = 0.0, t0
            try:
                _, atoms = plan_performance(seqs, keys, alphabets, params=params, stats=stats, n_keys=n_keys)
                t1 = time.perf_counter()
                got = fuse_search(searcher, atoms, limit=limit if page_fusion else page, atom_limit=10_000,
                                  keyframes=keyframes, per_motion=not page_fusion, ranking=not page_fusion)
                engine_s = sum(got.stats.get("atom_ms", ())) / 1000
            except MotionkeysError as exc:
                log.debug("fused query %d failed: %s", q, exc)
            t2 = time.perf_counter()
            if got is not None:
                got.results  # noqa: B018 - perform's page, as perform reads it
            t3 = time.perf_counter()
            if fastest is None or t2 - t0 < fastest[0]:
                fastest = (t2 - t0, (t1 - t0, engine_s, max(t2 - t1 - engine_s, 0.0), t3 - t2))
        seconds.append(fastest[0])
        split.append(fastest[1])
        ids, sc = ranked_from_page(got, q, limit)
        ranked.append(ids)
        scores.append(sc)
    run = Run(name, ranked, seconds, scores)
    run.split = split  # type: ignore[attr-defined]
    return run


# ----------------------------------------------------------------------------- speed at scale

def replicate_keys(mks, alphabets, reps: int, seed: int = 0, relabel: bool = True):
    """The database ``reps`` times: replica 0 is the real clips, each other replica of a clip
    drops or doubles every keyframe with p = 0.05 (time stretch) and, with ``relabel``, maps
    each key's symbols through its own random permutation, so replicas are different motions
    with real statistics rather than near-copies whose matches grow with the copies (as
    ``benchmarks/query.py`` does)."""
    from keys.sequence import KeySequence, MotionKeys

    out = list(mks)
    for rep in range(1, reps):
        rng = np.random.default_rng([seed, rep])
        perms = {}
        for mk in mks:
            n = len(next(iter(mk.sequences.values())))
            r = rng.random(n)
            count = np.where(r < 0.05, 0, np.where(r < 0.10, 2, 1))
            count[0] = max(count[0], 1)
            idx = np.repeat(np.arange(n), count)
            f0 = next(iter(mk.sequences.values())).frames[idx]
            frames = f0[0] + np.cumsum(np.maximum(np.diff(f0, prepend=f0[0] - 1), 1)) - 1  # doubled: +1 frame
            seqs = {}
            for k, seq in mk.sequences.items():
                sym = seq.symbols[idx]
                if relabel and k in alphabets:
                    size = alphabets[k].size
                    perm = perms.setdefault(k, rng.permutation(size))
                    sym = perm[np.clip(sym, 0, size - 1)]
                seqs[k] = KeySequence(k, frames, frames / 30.0, sym.astype(seq.symbols.dtype))
            out.append(MotionKeys(f"{mk.name}#{rep}", (frames[-1] + 1) / 30.0, 30.0, seqs, "replica"))
    return out


def speed_at_scale(reps: int, mks, alphabets, clips, queries, *, n_queries: int, limit: int, dtw_step: int,
                   stillness: float, page_fusion: bool = False) -> None:
    """Median ms per query of the fused search (key selection included, timed as
    :func:`run_fused` times it, cold) and of subsequence DTW (as :func:`run_dtw`) over a database ``reps`` times bandai1 (:func:`replicate_keys`; DTW's series are the
    replicated clips' features, time-stretched alike), on ``n_queries`` evenly spread queries."""
    from capture.querybuild import plan_performance
    from dtaidistance.subsequence.dtw import subsequence_alignment

    from index.fuse import fuse_search

    db = replicate_keys(mks, alphabets, reps)
    workdir = Path(tempfile.mkdtemp(prefix="motionkeys-quality-scale-"))
    searcher, _ = open_searcher(db, alphabets, workdir)
    stats = KeyStats.from_info(searcher.info())
    params = QueryParams(tolerance=1, max_segments=3)
    sample = [queries[i] for i in np.linspace(0, len(queries) - 1, n_queries).round().astype(int)]
    fused = []
    for q in sample:
        forget_queries(searcher)  # cold, as run_fused times bandai1
        t0 = time.perf_counter()
        try:
            _, atoms = plan_performance(mks[q].sequences, None, alphabets, params=params, stats=stats)
            fuse_search(searcher, atoms, limit=limit if page_fusion else PERFORM_PAGE, atom_limit=10_000,
                        keyframes=stats.keyframes, per_motion=not page_fusion, ranking=not page_fusion)
        except MotionkeysError:
            continue
        fused.append(time.perf_counter() - t0)
    feats = [normalised_features(c.motion.positions, c.motion.fps, dtw_step, False) for c in clips]
    series = list(feats)
    for rep in range(1, reps):  # the same time stretch as the key replicas, on DTW's frames
        rng = np.random.default_rng([1, rep])
        for f in feats:
            r = rng.random(len(f))
            count = np.where(r < 0.05, 0, np.where(r < 0.10, 2, 1))
            count[0] = max(count[0], 1)
            series.append(np.ascontiguousarray(np.repeat(f, count, axis=0)))
    dtw = []
    for q in sample[: max(3, n_queries // 3)]:  # DTW grows with the database: fewer queries
        t0 = time.perf_counter()
        a, b = dtw_span(mks[q].sequences, stillness, dtw_step)
        query = feats[q][a:b + 1]
        dist = np.full(len(series), np.inf)
        for m, x in enumerate(series):
            if m != q:
                dist[m] = float(np.min(subsequence_alignment(query, x, use_c=True).matching_function()))
        np.argsort(dist, kind="stable")
        dtw.append(time.perf_counter() - t0)
    if hasattr(searcher, "close"):
        searcher.close()
    shutil.rmtree(workdir, ignore_errors=True)  # up to 150 MB at x100
    hours = sum(mk.duration for mk in db) / 3600
    f_ms, d_ms = 1000 * float(np.median(fused)), 1000 * float(np.median(dtw))
    print(f"x{reps:<4} {len(db):>6} motions {hours:6.1f} h  fused search {f_ms:8.1f} ms/query ({len(fused)} queries)  "
          f"subsequence DTW {d_ms:9.1f} ms/query ({len(dtw)})  DTW / fused {d_ms / f_ms:6.1f}x")


# ----------------------------------------------------------------------------- report

def fmt_row(name: str, s: dict) -> str:
    return (f"{name:<34} {s['mAP']:6.3f} {s['P@1']:6.3f} {s['P@5']:6.3f} {s['P@10']:6.3f} "
            f"{s['empty']:6.3f} {s['ms/query']:10.2f}")


HEADER = f"{'method':<34} {'mAP':>6} {'P@1':>6} {'P@5':>6} {'P@10':>6} {'empty':>6} {'ms/query':>10}"


def print_per_content(runs: list[tuple[str, dict]], names: list[str], labels: np.ndarray, queries: list[int]) -> None:
    print("\nper content (mAP / P@1):")
    print(f"{'content':<14} {'n':>3} " + " ".join(f"{n[:22]:>22}" for n, _ in runs))
    qlabels = labels[queries]
    for lab, lname in enumerate(names):
        sel = qlabels == lab
        if not sel.any():
            continue
        cells = [f"{np.nanmean(s['per']['ap'][sel]):10.3f} / {np.mean(s['per']['p1'][sel]):5.2f}   " for _, s in runs]
        print(f"{lname:<14} {int(sel.sum()):>3} " + " ".join(f"{c:>22}" for c in cells))


def print_confusion(title: str, m: np.ndarray, names: list[str]) -> None:
    short = [n[:6] for n in names] + ["none"]
    print(f"\ntop-1 confusion, {title} (rows: query content, columns: content of the first result)")
    print(f"{'':<12}" + "".join(f"{s:>7}" for s in short))
    for i, row in enumerate(m):
        if row.sum():
            print(f"{names[i][:12]:<12}" + "".join(f"{v:>7}" if v else f"{'.':>7}" for v in row))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "motionkeys-quality-cache")
    ap.add_argument("--limit", type=int, default=200, help="ranked motions scored per query")
    ap.add_argument("--page", type=int, default=PERFORM_PAGE,
                    help="Results the fused search builds per query (perform's page; the ranking beyond it is "
                         "scored as arrays); --page 200 builds every scored motion's Result, as before")
    ap.add_argument("--tolerance", type=int, default=QueryParams.tolerance)
    ap.add_argument("--edits", type=float, default=QueryParams.edits)
    ap.add_argument("--max-segments", type=int, default=QueryParams.max_segments)
    ap.add_argument("--min-run", type=int, default=QueryParams.min_run)
    ap.add_argument("--single-bits", type=float, default=QueryParams.single_bits,
                    help="surprisal (bits) a value held throughout needs to be a one-run atom (inf = never); "
                         "offline rows only (the live perform row runs perform's defaults)")
    ap.add_argument("--combine", choices=("or", "and"), default=QueryParams.combine)
    ap.add_argument("--n-keys", type=int, default=3)
    ap.add_argument("--keys", help="a fixed key set K1,K2 instead of automatic selection")
    ap.add_argument("--dtw-step", type=int, default=3, help="DTW frame step (3 = 10 Hz)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed runs per query of the fused search and of DTW; the fastest counts (default 3)")
    ap.add_argument("--no-dtw", action="store_true")
    ap.add_argument("--no-live", action="store_true")
    ap.add_argument("--no-fixed", action="store_true")
    ap.add_argument("--no-soft", action="store_true", help="skip the (slow) soft-AND run")
    ap.add_argument("--noise", choices=("index", "synthetic", "none"), default="index",
                    help="sensor-noise sensitivity for key selection: measured on the database's clips and "
                         "stored in the index as `motionkeys index build` does (default), perform's start-up "
                         "estimate on synthetic motions (an index without it), or none offline (live "
                         "perform then estimates it on synthetic motions)")
    ap.add_argument("--queries", type=int, default=0, help="only N queries spread over the clips (0 = all)")
    ap.add_argument("--scale", default="", metavar="R1,R2", help="also time the fused search and DTW on the "
                    "database replicated R times (e.g. 10,30; replicas relabelled and time-stretched)")
    ap.add_argument("--scale-queries", type=int, default=30, help="queries per --scale size")
    ap.add_argument("--tie-orders", type=int, default=5, help="random tie orders to average over (0 = skip)")
    ap.add_argument("--show", type=int, default=0, help="print the first N query texts")
    ap.add_argument("--page-fusion", action="store_true",
                    help="fuse each atom's page of results (the path before per-motion best matches)")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(message)s")
    if not args.verbose:
        for noisy in ("index", "keys", "capture"):
            logging.getLogger(noisy).setLevel(logging.WARNING)

    t0 = time.perf_counter()
    clips, names = load_clips(args.data, args.cache)
    labels = np.array([c.label for c in clips])
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    registry, alphabets, mks = extract_all([c.motion for c in clips])
    t_extract = time.perf_counter() - t0
    key_noise = None
    t0 = time.perf_counter()
    if args.noise == "index":
        # label-free, as `motionkeys index build` does: a seeded sample of the database's own
        # clips replayed through the simulated sensor (capture.noisestats; stored in the index)
        from capture.noisestats import motions_noise

        key_noise = motions_noise([c.motion for c in clips], alphabets)
    elif args.noise == "synthetic":
        from capture.keyselect import synthetic_noise

        key_noise_offline = synthetic_noise(alphabets)
    t_noise = time.perf_counter() - t0
    workdir = Path(tempfile.mkdtemp(prefix="motionkeys-quality-"))
    searcher, engine = open_searcher(mks, alphabets, workdir, key_noise)
    # the statistics perform gets from the index (counts, lengths, build-time noise if any)
    stats = KeyStats.from_info(searcher.info()) if engine == "index.engine" else None
    stats = stats or KeyStats.from_motion_keys(mks, alphabets)
    if args.noise == "synthetic":
        stats = stats.with_noise(key_noise_offline)
    if stats.noise:
        fragile = sorted(stats.noise, key=stats.noise.get, reverse=True)[:6]
        print(f"noise sensitivity ({args.noise}, {t_noise:.1f} s; most fragile keys): "
              + ", ".join(f"{k} {stats.noise[k]:.2f}" for k in fragile))
    counts = np.bincount(labels, minlength=len(names))
    queries = [i for i in range(len(clips)) if counts[labels[i]] > 1]  # a lone clip has nothing to find
    if args.queries:  # an evenly spread subset (every content represented)
        queries = [queries[i] for i in np.linspace(0, len(queries) - 1, args.queries).round().astype(int)]
    print(f"bandai1: {len(clips)} clips, {len(names)} contents, {len(queries)} queries "
          f"(clips whose content has no other clip are not queries); engine: {engine}")
    print(f"load {t_load:.1f} s, extract {t_extract:.1f} s, {len(alphabets)} keys; "
          f"leave-one-out: one index of all clips, the query clip dropped from its own results")

    perform_params = QueryParams(tolerance=args.tolerance, edits=args.edits)
    stats_params = QueryParams(tolerance=args.tolerance, edits=args.edits, max_segments=args.max_segments,
                               min_run=args.min_run, combine=args.combine, single_bits=args.single_bits)
    fixed = args.keys.split(",") if args.keys else None
    seqs = [mks[q].sequences for q in queries]

    def perform_like(name, sequences, with_stats, p=perform_params):
        """One ``build_query`` text per clip, keys chosen by ``select_keys`` (what
        capture.perform.Performer sent before it used the fused search; with the index's
        statistics when ``with_stats``)."""
        st = stats if with_stats else None
        if fixed is None:
            keys_per = []
            for sq in sequences:
                try:
                    keys_per.append(select_keys(sq, alphabets, stats=st, params=p, n_keys=args.n_keys))
                except MotionkeysError:
                    keys_per.append([])
        ranked, seconds, texts, failures, scores = [], [], [], 0, []
        for i, (q, sq) in enumerate(zip(queries, sequences)):
            keys = fixed if fixed is not None else keys_per[i]
            one = run_keys(name, searcher, [sq], alphabets, [q], keys=keys, params=p, stats=st, limit=args.limit)
            ranked += one.ranked
            seconds += one.seconds
            scores += one.scores
            texts += one.texts
            failures += one.failures
        run = Run(name, ranked, seconds, scores)
        run.texts, run.failures = texts, failures  # type: ignore[attr-defined]
        return run

    print(f"perform's query params: {perform_params}\nwith statistics: {stats_params}")
    main_run = perform_like("one OR query (no index stats)", seqs, False)
    for q, text in list(zip(queries, main_run.texts))[: args.show]:
        print(f"  {clips[q].name}: {text}")
    runs = [(main_run.name, summarise(main_run, labels, queries), main_run)]
    run = perform_like("+ index statistics", seqs, True, stats_params)
    runs.append((run.name, summarise(run, labels, queries), run))
    if not args.no_soft:
        soft = QueryParams(tolerance=args.tolerance, max_segments=4, combine="soft", single_bits=args.single_bits)
        run = perform_like("soft AND + statistics", seqs, True, soft)
        runs.append((run.name, summarise(run, labels, queries), run))
    fused_params = QueryParams(tolerance=args.tolerance, max_segments=3, single_bits=args.single_bits)
    fused_kw = dict(n_keys=args.n_keys, params=fused_params, stats=stats, limit=args.limit,
                    page_fusion=args.page_fusion, page=args.page, repeats=args.repeats)
    # first in the queries' order with the engine's memo of compiled queries kept from one
    # query to the next (as a server keeps it), then the scored run, cold
    forget_queries(searcher)
    warm = run_fused("fused search, compiled queries kept", searcher, seqs, alphabets, queries, cold=False,
                     **{**fused_kw, "repeats": 1})  # a repeat would find its own atoms compiled
    run = run_fused("fused search + statistics", searcher, seqs, alphabets, queries, **fused_kw)
    runs.append((run.name, summarise(run, labels, queries), run))
    what = "pages" if args.page_fusion else f"per-motion best matches, a page of {args.page} + the whole ranking"
    for r, how in ((run, f"cold: every query's atoms compiled anew; fastest of {args.repeats}"),
                   (warm, "compiled queries kept between queries, as a server keeps them; one run each")):
        plan, engine_s, rest, page_s = np.median(np.array(r.split), axis=0) * 1000
        print(f"fused search per query ({what}; {how}), medians: {1000 * np.median(r.seconds):.3f} ms = "
              f"plan {plan:.3f} + engine {engine_s:.3f} + fusion {rest:.3f}; reading the page of "
              f"{args.page} Results afterwards, as perform prints them: {page_s:.3f} ms more")
    if warm.ranked != run.ranked:
        log.warning("the fused rankings differ between the cold and the warm run")

    if not args.no_dtw:
        for with_vel in (False, True):
            feats = [normalised_features(c.motion.positions, c.motion.fps, args.dtw_step, with_vel) for c in clips]
            name = "subsequence DTW" + (" +root velocity" if with_vel else "")
            run = run_dtw(name, feats, [mk.sequences for mk in mks], queries, stillness=perform_params.stillness,
                          step=args.dtw_step, repeats=args.repeats)
            runs.append((name, summarise(run, labels, queries), run))

    if not args.no_live:
        t0 = time.perf_counter()
        from capture.perform import stats_from_info

        run = run_perform_live("live: perform (simulated sensor)", searcher, alphabets, clips, queries,
                               limit=args.limit, tolerance=args.tolerance, edits=args.edits,
                               stats=stats_from_info(searcher.info(), alphabets),  # as perform gets them
                               page_fusion=args.page_fusion)
        runs.append((run.name, summarise(run, labels, queries), run))
        print(f"live perform run: {run.note}; {time.perf_counter() - t0:.0f} s")
        live = [live_sequences(clips[q].motion, registry, alphabets, seed=q) for q in queries]
        run = perform_like("live keys + index statistics", live, True, stats_params)
        runs.append((run.name, summarise(run, labels, queries), run))
        run = run_fused("live keys, fused + statistics", searcher, live, alphabets, queries, n_keys=args.n_keys,
                        params=fused_params, stats=stats, limit=args.limit, page_fusion=args.page_fusion)
        runs.append((run.name, summarise(run, labels, queries), run))

    if args.scale:
        print("\nspeed at scale (database replicated; medians; key selection included):")
        for reps in [int(x) for x in args.scale.split(",") if x]:
            speed_at_scale(reps, mks, alphabets, clips, queries, n_queries=args.scale_queries, limit=args.limit,
                           dtw_step=args.dtw_step, stillness=perform_params.stillness,
                           page_fusion=args.page_fusion)

    if not args.no_fixed and fixed is None:
        # fixed key sets searched the fused way (the best method), chosen ON THESE LABELS:
        # an optimistic bound for any fixed set, against which automatic selection is judged
        def fixed_map(keys):
            run = run_fused("", searcher, seqs, alphabets, queries, n_keys=len(keys), params=fused_params,
                            stats=stats, limit=args.limit, keys=keys, page_fusion=args.page_fusion)
            return summarise(run, labels, queries)["mAP"], run

        singles = sorted(((fixed_map([key])[0], key) for key in sorted(alphabets)), reverse=True)
        print("\nbest single fixed keys (mAP, fused search): " + ", ".join(f"{k} {v:.3f}" for v, k in singles[:8]))
        best_set, best_map = [singles[0][1]], singles[0][0]
        for _ in range(args.n_keys - 1):  # greedy forward selection over the 8 best singles
            trials = [(fixed_map(best_set + [key])[0], key) for _, key in singles[:8] if key not in best_set]
            if not trials or max(trials)[0] <= best_map:
                break
            best_map, key = max(trials)
            best_set.append(key)
        _, run = fixed_map(best_set)
        runs.append(("best fixed set (tuned on labels)", summarise(run, labels, queries), run))
        print(f"best fixed key set (greedy on these labels, fused search): {','.join(best_set)}")

    print("\n" + HEADER)
    for name, s, _ in runs:
        print(fmt_row(name, s))
    fused_run = next(r for name, _, r in runs if name == "fused search + statistics")
    fused_ms = 1000 * float(np.median(fused_run.seconds))
    paged_ms = 1000 * float(np.median([t + sp[3] for t, sp in zip(fused_run.seconds, fused_run.split)]))
    warm_ms = 1000 * float(np.median(warm.seconds))
    for name, s, _ in runs:
        if name.startswith("subsequence DTW") and fused_ms > 0:
            print(f"time ratio {name} / fused search: {s['ms/query'] / fused_ms:.1f}x (median per query, cold; "
                  f"{s['ms/query'] / paged_ms:.1f}x with perform's page of {args.page} Results read; "
                  f"{s['ms/query'] / warm_ms:.1f}x with compiled queries kept)")
    print(f"failed or empty-built queries (motion keys): {getattr(main_run, 'failures', 0)}")

    print_per_content([(n, s) for n, s, _ in runs], names, labels, queries)
    idx = {n: i for i, n in enumerate(names)}
    pairs = [("walk-left", "walk-right"), ("walk", "walk-back"), ("bye", "byebye"), ("walk", "run"), ("run", "dash")]
    print("\npair confusion: share of top-5 results of one content that carry the other")
    print(f"{'pair':<24}" + "".join(f"{n[:22]:>24}" for n, _, _ in runs))
    for a, b in pairs:
        if a in idx and b in idx:
            print(f"{a + ' / ' + b:<24}" + "".join(f"{pair_confusion(r, labels, queries, idx[a], idx[b]):>24.3f}" for _, _, r in runs))
    if args.tie_orders > 0:
        print(f"\nties in random order (mean of {args.tie_orders} orders of the motions left tied, which the tables "
              "above order by motion id, i.e. file name); tied@5: share of queries whose 5th and 6th results tie")
        print(f"{'method':<34} {'tied@5':>6} {'mAP':>6} {'P@1':>6} {'P@5':>6} " + " ".join(f"{a[:6] + '/' + b[:6]:>13}" for a, b in pairs))
        for name, _, r in runs:
            rows = []
            for seed in range(args.tie_orders):
                sr = shuffle_ties(r, seed)
                sm = summarise(sr, labels, queries)
                rows.append([sm["mAP"], sm["P@1"], sm["P@5"]] + [pair_confusion(sr, labels, queries, idx[a], idx[b]) for a, b in pairs])
            m = np.mean(rows, axis=0)
            print(f"{name:<34} {tied_at(r, 5):6.3f} " + " ".join(f"{v:6.3f}" for v in m[:3]) + " "
                  + " ".join(f"{v:13.3f}" for v in m[3:]))
    for name, _, r in runs:
        if name in (main_run.name, "fused search + statistics", "subsequence DTW"):
            print_confusion(name, confusion(r, labels, queries, len(names)), names)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Subcommands of this package (registered by ``server.cli``): capture, replay, perform."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)

DEFAULT_PUBLISH = "tcp://127.0.0.1:5556"


def register(sub: argparse._SubParsersAction) -> None:
    """Add this package's subcommands to the ``motionkeys`` parser."""
    p = sub.add_parser("capture", help="track a performer live (OpenNI2 + NiTE2) and publish pose frames",
                       description="Open an OpenNI2 device, track skeletons with NiTE2, publish pose frames "
                                   "(docs/wire.md) and optionally record them (.npz) and raw depth (.oni).")
    p.add_argument("--device", metavar="URI", help="OpenNI2 device URI (default: the first device found)")
    p.add_argument("--publish", metavar="ENDPOINT", default=DEFAULT_PUBLISH, help=f"PUB endpoint (default {DEFAULT_PUBLISH}; '' = none)")
    p.add_argument("--record", metavar="FILE.npz", help="record skeletons incrementally (docs/recording-format.md)")
    p.add_argument("--oni", metavar="FILE.oni", help="also record raw depth with OpenNI2's Recorder")
    p.add_argument("--user", type=int, metavar="ID", help="track this NiTE2 user id (default: the closest tracked user)")
    p.add_argument("--frames", type=int, metavar="N", help="stop after N pose frames")
    p.set_defaults(func=_capture)

    r = sub.add_parser("replay", help="publish pose frames from a recording (.npz, .oni) or a motion file (BVH)",
                       description="Publish exactly what capture would: .npz recordings as recorded, .oni through "
                                   "OpenNI2 playback and NiTE2, BVH/ASF-AMC as a simulated sensor performance.")
    r.add_argument("rec", metavar="REC", help=".npz, .npz.part, .oni, .bvh, .asf or .amc")
    r.add_argument("--publish", metavar="ENDPOINT", default=DEFAULT_PUBLISH, help=f"PUB endpoint (default {DEFAULT_PUBLISH}; '' = none)")
    r.add_argument("--speed", default="1", help="1 = real time (any factor), max = as fast as possible")
    r.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    r.add_argument("--user", type=int, metavar="ID", help=".oni only: the NiTE2 user to follow")
    r.add_argument("--seed", type=int, default=0, help="BVH only: seed of the simulated sensor noise")
    r.add_argument("--record", metavar="FILE.npz", help="BVH only: also write the simulated sensor session as a recording")
    r.set_defaults(func=_replay)

    f = sub.add_parser("perform", help="query the index server by performing (pose frames -> keys -> query)",
                       description="Subscribe to pose frames (or read a recording), find each performance "
                                   "(motion after stillness, stillness after motion, or --window; or Enter "
                                   "presses with --trigger key), extract its "
                                   "keys with the streaming extractor, search one atomic query per selected key and "
                                   "print the results fused per motion, by the server when it can "
                                   "(docs/perform.md).")
    f.add_argument("--source", default=DEFAULT_PUBLISH, metavar="tcp://...|REC",
                   help=f"pose publisher endpoint (default {DEFAULT_PUBLISH}) or a file replay accepts")
    f.add_argument("--server", default="tcp://127.0.0.1:5555", metavar="ENDPOINT", help="index server (motionkeys serve)")
    f.add_argument("--keys", metavar="K1,K2,...|list", help="keys to query on (default: chosen per performance); 'list' shows them")
    f.add_argument("--window", type=float, metavar="SECONDS", help="a performance lasts this long after it starts")
    f.add_argument("--trigger", choices=("motion", "key"), default="motion",
                   help="motion: start at motion after stillness, end at stillness after motion (default); "
                        "key: Enter starts a performance and Enter ends it")
    # test hook: frame numbers (0-based, as the source delivers them) at which Enter counts as
    # pressed, instead of reading stdin; makes --trigger key deterministic on a recording
    f.add_argument("--trigger-presses-at", metavar="N1,N2,...", help=argparse.SUPPRESS)
    f.add_argument("--tolerance", type=int, default=1, help="symbols either side that still match (default 1)")
    f.add_argument("--edits", type=float, default=0.0, help="edit budget per query segment, 0..1 (default 0)")
    f.add_argument("--limit", type=int, default=10, help="results to print per performance")
    f.add_argument("--no-denoise", action="store_true",
                   help="give the extractor the skeleton as the sensor tracked it, without the denoising "
                        "stage (docs/perform.md, 'Denoising'): for clean sources such as mocap replays")
    f.add_argument("--timeout", type=float, default=3.0, metavar="S", help="server timeout per attempt (s)")
    f.add_argument("--retries", type=int, default=2, help="further attempts when the server does not answer")
    f.add_argument("--count", type=int, metavar="N", help="stop after N performances")
    f.add_argument("--keep-listening", action="store_true", help="do not stop at the publisher's end-of-stream")
    f.add_argument("--json", action="store_true", help="one JSON object per performance")
    f.set_defaults(func=_perform)


def parse_speed(text: str) -> float | None:
    """``--speed``: a positive factor, or ``max`` (None: as fast as possible)."""
    from keys.errors import MotionkeysError

    if text == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise MotionkeysError(f"--speed must be a positive factor or 'max', got {text!r}")
    return value


def _new_recording(path: str) -> None:
    """Refuse to record over a recording (or a crashed writer's ``.part``) already on disk."""
    from keys.errors import InputError
    from keys.recording import PART_SUFFIX

    target = Path(path)
    part = target.with_name(target.name + PART_SUFFIX)
    for existing in (target, part):
        if existing.exists():
            raise InputError(existing, "exists; --record will not write over a recording "
                                       "(choose another name or delete it first)")


def _check_perform_args(args: argparse.Namespace) -> None:
    """Flag values that would be silently clamped or ignored are refused instead."""
    from keys.errors import MotionkeysError

    if args.window is not None and not args.window > 0:
        raise MotionkeysError(f"--window must be positive, got {args.window}")
    if args.tolerance < 0:
        raise MotionkeysError(f"--tolerance must be >= 0 symbols, got {args.tolerance}")
    if not 0 <= args.edits <= 1:
        raise MotionkeysError(f"--edits is a budget per query segment in 0..1, got {args.edits}")
    if args.limit < 0:
        raise MotionkeysError(f"--limit must be >= 0, got {args.limit}")
    if args.count is not None and args.count < 1:
        raise MotionkeysError(f"--count must be at least 1, got {args.count}")
    if args.keys is not None and not [k for k in args.keys.split(",") if k.strip()]:
        raise MotionkeysError("--keys names no key (give K1,K2,... or 'list')")
    if args.trigger_presses_at is not None:
        if args.trigger != "key":
            raise MotionkeysError("--trigger-presses-at is for --trigger key")
        try:
            presses = [int(x) for x in args.trigger_presses_at.split(",") if x.strip()]
        except ValueError:
            presses = [-1]
        if not presses or min(presses) < 0:
            raise MotionkeysError(f"--trigger-presses-at takes frame numbers >= 0, got {args.trigger_presses_at!r}")


def _read_presses(stream, segmenter) -> None:
    """Stdin reader (a daemon thread): each line is an Enter press; EOF closes the trigger."""
    try:
        for _ in stream:
            segmenter.press()
    except (OSError, ValueError):  # stdin closed under us
        pass
    segmenter.close()


def _pressed_at(frames, segmenter, at: set[int]):
    """Test hook of --trigger key: a press before each frame numbered in ``at``."""
    n = 0
    for f in frames:
        if hasattr(f, "seq"):
            if n in at:
                segmenter.press()
            n += 1
        yield f


def _capture(args: argparse.Namespace) -> int:
    from capture.oni import make_playable
    from capture.publish import PosePublisher
    from capture.sensor import CaptureSession, NiteTracker, UserSelector
    from keys.recording import RecordingWriter

    if args.record:
        _new_recording(args.record)
    tracker = NiteTracker(args.device)  # NiTE2 is checked first: one clear line when it is absent
    publisher = PosePublisher(args.publish) if args.publish else None
    writer = (RecordingWriter(args.record, fps=30, frame="camera_mm", source={"device": tracker.uri})
              if args.record else None)
    recorder = depth = None
    if args.oni:
        from openni import openni2

        depth = tracker.device.create_depth_stream()
        recorder = openni2.Recorder(str(args.oni).encode())
        recorder.attach(depth)
        recorder.start()
        depth.start()
    session = CaptureSession(tracker.observations(), selector=UserSelector(user=args.user),
                             publish=publisher.send if publisher else None, writer=writer, source_name=tracker.uri)
    try:
        stats = session.run(max_frames=args.frames)
    finally:
        if recorder is not None:
            recorder.stop()
            recorder.close()
            depth.stop()
            make_playable(args.oni)
        if publisher is not None:
            publisher.send_end("capture stopped")
            publisher.close()
    print(f"captured {stats.poses} pose frames ({stats.no_user} frames without a tracked user)"
          + (f"; recorded {args.record}" if args.record else ""))
    return 0


def _replay(args: argparse.Namespace) -> int:
    from capture.publish import PosePublisher
    from capture.replay import MOTION_SUFFIXES, open_source, replay
    from keys.errors import MotionkeysError

    speed = parse_speed(args.speed)
    rec = Path(args.rec)
    if args.record:
        if rec.suffix.lower() not in MOTION_SUFFIXES:
            raise MotionkeysError("--record is for motion files (BVH, ASF/AMC): a recording is already recorded")
        _new_recording(args.record)
        from capture.simulate import simulate, write_track
        from keys.io import load_motion

        write_track(simulate(load_motion(rec), seed=args.seed), args.record, source={"seed": args.seed})
        log.info("wrote %s", args.record)
    source = open_source(rec, seed=args.seed, user=args.user)
    if not args.publish:
        n = sum(1 for _ in source())
        print(f"read {n} pose frames from {rec} (not published)")
        return 0
    # a replay must not drop: let a --speed max burst queue up instead (live capture keeps 120)
    with PosePublisher(args.publish, hwm=0 if speed is None else 1000) as pub:
        try:
            n = replay(source, pub.send, speed=speed, loop=args.loop)
        finally:
            pub.send_end("end of replay")
    print(f"replayed {n} pose frames from {rec} to {args.publish}")
    return 0


def _perform(args: argparse.Namespace) -> int:
    import json
    import time

    from capture.perform import (
        KeySegmenter, PerformParams, Performer, Segmenter, alphabets_from_info, atom_limit_from_info, check_keys,
        format_result, server_fuses, stats_from_info,
    )
    from keys.errors import MotionkeysError

    if args.keys == "list":
        from keys.cli import print_registry
        from keys.registry import default_registry

        print_registry(default_registry())
        return 0
    _check_perform_args(args)
    from server.client import Client

    client = Client(args.server, timeout_s=args.timeout, retries=args.retries)
    info = client.info()  # fails fast, after retries, when the server is down
    alphabets = alphabets_from_info(info)
    if not alphabets:
        raise MotionkeysError(f"the index served at {args.server} lists no keys")
    stats = stats_from_info(info, alphabets)  # the index's symbol statistics + noise: key selection, ranking
    if stats is None:
        log.warning("the index served at %s reports no key statistics: keys chosen without them", args.server)
    # a server that lists the fuse op fuses the atoms where the index is (one round trip of the
    # printed results); an older one gets one query per atom, fused here (the same ranking)
    fuses = server_fuses(info)
    atom_limit = atom_limit_from_info(info, fuses)
    keys = check_keys([k.strip() for k in args.keys.split(",") if k.strip()], alphabets) if args.keys else None
    params = PerformParams(window_s=args.window)
    if args.trigger == "key":
        def said(kind: str) -> None:
            text = ("performing... press Enter to stop" if kind == "start"
                    else "performance ended; press Enter to start the next")
            print(text, file=sys.stderr, flush=True)

        segmenter = KeySegmenter(params, on_event=said)
    else:
        segmenter = Segmenter(params)
    performer = Performer(alphabets, lambda q, n: client.query(q, limit=n), keys=keys, params=params,
                          tolerance=args.tolerance, edits=args.edits, stats=stats, limit=max(args.limit, 1),
                          atom_limit=atom_limit, segmenter=segmenter,
                          fuse_fn=client.fuse if fuses else None,
                          **({"denoise": None} if args.no_denoise else {}))
    log.info("planner warm-up %.2f s", performer.warm())  # before the first performance, not after it
    sub = None
    if "://" in args.source:
        from capture.perform import subscribed_frames
        from capture.publish import PoseSubscriber

        sub = PoseSubscriber(args.source)
        stream = subscribed_frames(sub, keep_listening=args.keep_listening)
        print(f"listening for pose frames on {args.source} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    else:
        from capture.replay import open_source, paced

        stream = open_source(args.source)()
        if args.trigger == "key" and args.trigger_presses_at is None:
            stream = paced(stream, 1.0)  # Enter presses need the recording at its own pace
    if args.trigger == "key":
        if args.trigger_presses_at is not None:
            stream = _pressed_at(stream, segmenter, {int(x) for x in args.trigger_presses_at.split(",") if x.strip()})
        else:
            import threading

            threading.Thread(target=_read_presses, args=(sys.stdin, segmenter), name="enter-presses",
                             daemon=True).start()
            print("press Enter to start a performance, Enter again to end it (end of input stops triggering)",
                  file=sys.stderr, flush=True)
    t0 = time.process_time()
    count = 0
    try:
        for res in performer.run(stream):
            count += 1
            if args.json:
                page = res.page
                print(json.dumps({"performance": res.index, "frames": res.frames, "keyframes": res.keyframes,
                                  "duration_s": res.duration_s, "keys": res.keys, "queries": res.queries,
                                  "error": res.error, "timings_ms": res.timings, "fused_by": res.fused_by,
                                  "results": page.to_json()["results"][:args.limit] if page is not None else []}), flush=True)
            else:
                print(format_result(res, args.limit), flush=True)
            if args.count is not None and count >= args.count:
                break
    except KeyboardInterrupt:
        pass
    finally:
        if sub is not None:
            sub.close()
        client.close()
    st = performer.cleaner.stats
    extra = ""
    if sub is not None:
        ss = sub.stats
        extra = f"; {ss.bad_messages} bad messages, {ss.seq_missing} frames lost before us"
    cpu = time.process_time() - t0
    print(f"{count} performance(s); {st.summary()}{extra}; extractor {performer.push_seconds:.2f} s CPU "
          f"of {cpu:.2f} s", flush=True)
    return 0

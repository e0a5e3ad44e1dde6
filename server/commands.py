"""Subcommands of this package (registered by ``server.cli``): serve, query, keygen."""
from __future__ import annotations

import argparse
import json
import os
import sys

from keys.errors import MotionkeysError


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``serve``, ``query`` and ``keygen`` to the ``motionkeys`` parser."""
    p = sub.add_parser("serve", help="keep an index resident and answer queries over ZeroMQ",
                       description="Serve an index over ZeroMQ (protocol: docs/protocol.md). Binds loopback "
                                   "unless --allow-remote; SIGHUP reloads, SIGINT/SIGTERM stop cleanly.")
    p.add_argument("--index", required=True, metavar="IDX", help="the index to serve")
    p.add_argument("--bind", default="tcp://127.0.0.1:5555", metavar="ENDPOINT",
                   help="ZeroMQ endpoint to bind (default tcp://127.0.0.1:5555; port * picks a free one)")
    p.add_argument("--workers", type=int, default=2 * (os.cpu_count() or 1), metavar="N",
                   help="worker processes (default: 2 per CPU, so that cheap queries pass slow ones); "
                        "each maps the same index files")
    p.add_argument("--time-budget", type=float, default=2.0, metavar="S",
                   help="per-query time budget in seconds (requests may ask for less; default 2)")
    p.add_argument("--max-results", type=int, default=1000, metavar="N", help="largest page (default 1000)")
    p.add_argument("--max-request-bytes", type=int, default=64 * 1024, metavar="N",
                   help="largest request frame answered (default 65536)")
    p.add_argument("--max-queue", type=int, default=1024, metavar="N",
                   help="queries waiting for a worker before new ones get 'busy' (default 1024)")
    p.add_argument("--pipeline", type=int, default=4, metavar="N",
                   help="queries a worker holds at once: the one it runs and the next ones, so that it never "
                        "waits for the broker in between (default 4; 1: one at a time)")
    p.add_argument("--active-workers", type=int, default=os.cpu_count() or 1, metavar="N",
                   help="workers that take queries while none is held up by a slow one; the others are spares "
                        "for when some are (default: one per CPU, the least CPU per reply and the shortest "
                        "tail; 0: all of them, which holds up better on a machine other jobs load)")
    p.add_argument("--drain", type=float, default=5.0, metavar="S",
                   help="on SIGINT/SIGTERM, how long queries in flight may still finish (default 5)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow binding a non-loopback address (use with --curve)")
    p.add_argument("--curve", metavar="DIR", help="require CURVE authentication with the keys in DIR (keygen)")
    p.add_argument("--searcher", default="index.engine:open_index", metavar="MODULE:CALLABLE",
                   help="factory called with IDX in each worker (default index.engine:open_index; "
                        "tests use server.fake:open_fake)")
    p.set_defaults(func=_serve)

    p = sub.add_parser("query", help="run one query on a server or a local index and print the results",
                       description="Run QUERY (the query language, or its JSON tree when it starts with '{').")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--server", metavar="ENDPOINT", help="ask a running server, e.g. tcp://127.0.0.1:5555")
    where.add_argument("--index", metavar="IDX", help="open a local index instead")
    p.add_argument("query", metavar="QUERY")
    p.add_argument("--json", action="store_true", help="print the result page as JSON")
    p.add_argument("--limit", type=int, default=20, metavar="N", help="results per page (default 20)")
    p.add_argument("--offset", type=int, default=0, metavar="N", help="first result of the page (default 0)")
    p.add_argument("--time-budget", type=float, default=None, metavar="S", help="time budget of the query (s)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="per-attempt reply timeout (default 5)")
    p.add_argument("--retries", type=int, default=2, metavar="N", help="retries after a timeout (default 2)")
    p.add_argument("--curve", metavar="DIR", help="CURVE keys for the server (see keygen)")
    p.add_argument("--curve-name", default="client", metavar="NAME", help="client key pair in DIR (default client)")
    p.set_defaults(func=_query)

    p = sub.add_parser("keygen", help="make CURVE key pairs for serve --curve / query --curve",
                       description="Write DIR/server.key(_secret) (unless present), DIR/NAME.key(_secret), and "
                                   "authorise NAME in DIR/authorized/.")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--name", default="client", help="client name (default client)")
    p.add_argument("--force", action="store_true", help="replace existing keys")
    p.set_defaults(func=_keygen)


def _serve(args: argparse.Namespace) -> int:
    from server.app import Server, ServerConfig
    from server.protocol import Limits

    # "not x > 0" also refuses NaN, which "x <= 0" would let through
    if (not args.time_budget > 0 or not args.drain >= 0 or args.max_results < 1 or args.max_request_bytes < 256
            or args.max_queue < 1 or args.pipeline < 1 or args.active_workers < 0):
        raise MotionkeysError("--time-budget must be > 0, --drain >= 0, --max-results, --max-queue and --pipeline "
                              ">= 1, --active-workers >= 0, --max-request-bytes >= 256")
    limits = Limits(max_request_bytes=args.max_request_bytes, max_limit=args.max_results,
                    default_limit=min(100, args.max_results), default_time_budget_s=args.time_budget,
                    max_time_budget_s=args.time_budget)
    config = ServerConfig(index_path=args.index, bind=args.bind, workers=args.workers, limits=limits,
                          searcher=args.searcher, max_queue=args.max_queue, drain_s=args.drain,
                          curve_dir=args.curve, allow_remote=args.allow_remote, pipeline=args.pipeline,
                          active_workers=args.active_workers)

    def ready(endpoint: str) -> None:
        print(f"motionkeys: serving {args.index} on {endpoint} with {args.workers} workers", flush=True)

    status = Server(config, on_ready=ready).run()
    print("motionkeys: server stopped", flush=True)
    return status


def _parse_query(text: str) -> str | dict:
    if not text.lstrip().startswith("{"):
        return text
    try:
        tree = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MotionkeysError(f"query starts with '{{' but is not a JSON tree: {exc}") from None
    if not isinstance(tree, dict):
        raise MotionkeysError("a JSON query must be an object")
    return tree


def _query(args: argparse.Namespace) -> int:
    if args.limit < 0 or args.offset < 0:
        raise MotionkeysError("--limit and --offset must be >= 0")
    if args.time_budget is not None and not 0 < args.time_budget < 3600:
        raise MotionkeysError(f"--time-budget must be between 0 and 3600 s, got {args.time_budget}")
    q = _parse_query(args.query)
    if args.server:
        from server.client import Client

        with Client(args.server, timeout_s=args.timeout, retries=args.retries, curve_dir=args.curve,
                    curve_name=args.curve_name) as client:
            budget_ms = None if args.time_budget is None else args.time_budget * 1000.0
            page = client.query(q, limit=args.limit, offset=args.offset, time_budget_ms=budget_ms)
    else:
        from index.engine import open_index

        index = open_index(args.index)
        try:
            page = index.search(q, limit=args.limit, offset=args.offset, time_budget_s=args.time_budget)
        finally:
            close = getattr(index, "close", None)
            if callable(close):
                close()
    if args.json:
        json.dump(page.to_json(), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(format_page(page))
    return 0


def format_page(page) -> str:
    """A readable table of one ``SearchPage``: rank, motion, start, end, score."""
    rows = [("#", "motion", "start", "end", "score")]
    for rank, r in enumerate(page.results, start=page.offset + 1):
        rows.append((str(rank), r.motion_name, f"{r.start_time:.2f} s (kf {r.start_keyframe})",
                     f"{r.end_time:.2f} s (kf {r.end_keyframe})", f"{r.score:.3f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    align = (str.rjust, str.ljust, str.rjust, str.rjust, str.rjust)
    lines = ["  ".join(align[i](cell, widths[i]) for i, cell in enumerate(row)).rstrip() for row in rows]
    shown = len(page.results)
    if shown:
        summary = f"{page.total} result(s); showing {page.offset + 1}-{page.offset + shown}"
    else:
        summary = f"{page.total} result(s); none on this page (offset {page.offset})"
    if page.offset + shown < page.total and shown:
        summary += f"; next page: --offset {page.offset + shown}"
    lines = (lines if shown else []) + [summary]
    return "\n".join(lines) + "\n"


def _keygen(args: argparse.Namespace) -> int:
    from server.curve import keygen

    written = keygen(args.dir, args.name, force=args.force)
    for what, path in written.items():
        print(f"{what}: {path}")
    return 0

"""The broker's job scheduling, without sockets: which worker gets which job, how many each
may hold, which jobs are taken back, and what becomes of a dead worker's jobs.

``server.app`` owns the I/O (it writes the jobs and forwards the replies) and calls these;
every function here only reads and updates ``Job``s and ``Worker``s, so the rules can be
tested on their own (tests/test_server.py).

A worker holds a *pipeline*: the jobs sent to it and not answered yet, in order; ``jobs[0]``
runs, the others wait in the worker (it starts them without waiting for the broker).
``head_since`` is when ``jobs[0]`` started as far as the broker knows (when the reply before
it arrived, or when it was sent to an idle worker): a worker whose head has run longer than
``steal_after_s`` is *stalled* (a slow query): the jobs behind it are taken back
(``take_back``) and it gets none until it answers.
"""
from __future__ import annotations

import subprocess
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from server.protocol import Request

if TYPE_CHECKING:  # pragma: no cover
    from server.channel import Channel


@dataclass
class Job:
    """One query (or fuse) between its receipt and its reply. ``token``: 8 bytes naming it on a
    worker's link; ``received``, ``deadline``: ``time.monotonic()`` seconds."""

    token: bytes
    envelope: list[bytes]
    request: Request
    received: float
    deadline: float = 0.0  # kill the worker running it after this (its budget and a grace)
    requeued: bool = False  # handed on once from a worker that died before it started

    def budget_left(self, now: float) -> float:
        """Seconds of its time budget left at ``now`` (it counts from receipt); <= 0: none."""
        return self.request.params["time_budget_s"] - (now - self.received)


@dataclass
class Worker:
    """One worker process as the broker sees it."""

    ident: bytes
    generation: int
    proc: "subprocess.Popen | None"
    link: "Channel | None"  # None once closed
    state: str = "starting"  # starting -> idle <-> busy -> stopping; failed, gone
    jobs: "deque[Job]" = field(default_factory=deque)  # sent, unanswered, in order: jobs[0] runs
    head_since: float = 0.0  # when jobs[0] started, as the broker knows it (the reply before it)
    done: int = 0  # jobs answered
    depth: int = 1  # jobs it may hold (ServerConfig.pipeline and up, see adapt_depths)
    retiring: bool = False


def stalled(worker: Worker, now: float, steal_after_s: float) -> bool:
    """Whether ``worker``'s running job has run longer than ``steal_after_s``."""
    return bool(worker.jobs) and now - worker.head_since > steal_after_s


def open_workers(workers: list[Worker], active: int, now: float, steal_after_s: float) -> list[Worker]:
    """The workers that may take jobs now: serving (idle or busy), not stalled, at most
    ``active`` of them (those holding jobs first: they are running, their caches warm; a
    stalled one leaves its place to a spare), each with room below its ``depth``."""
    ready = [w for w in workers if w.state in ("idle", "busy") and not stalled(w, now, steal_after_s)]
    if len(ready) > active:
        ready.sort(key=lambda w: not w.jobs)
        del ready[active:]
    return [w for w in ready if len(w.jobs) < w.depth]


def hand(open_: list[Worker], job: Job, now: float, remaining: float, hard_grace_s: float) -> Worker:
    """Give ``job`` (``remaining`` seconds of budget left) to the worker of ``open_`` holding
    the fewest; a worker that is full afterwards leaves ``open_``. Its deadline: the budget,
    then a grace of max(``hard_grace_s``, half of what is left)."""
    worker = min(open_, key=lambda w: len(w.jobs))
    if not worker.jobs:
        worker.state, worker.head_since = "busy", now
    job.deadline = now + remaining + max(hard_grace_s, 0.5 * remaining)
    worker.jobs.append(job)
    if len(worker.jobs) >= worker.depth:
        open_.remove(worker)
    return worker


def answered(worker: Worker, token: bytes, now: float) -> Job:
    """The job of ``token`` (one ``worker`` holds) is answered: remove and return it; the
    worker starts its next one now (or is idle)."""
    worker.head_since = now
    worker.done += 1
    jobs = worker.jobs
    if jobs[0].token == token:
        job = jobs.popleft()
    else:  # out of order: never, short of a job taken back and handed to it again
        job = next(j for j in jobs if j.token == token)
        jobs.remove(job)
    if not jobs:
        worker.state = "idle"
    return job


def take_back(worker: Worker) -> list[Job]:
    """Remove and return (in order) the jobs waiting behind ``worker``'s running one."""
    waiting = [worker.jobs.pop() for _ in range(len(worker.jobs) - 1)]
    waiting.reverse()
    return waiting


def unsend(worker: Worker, count: int) -> list[Job]:
    """Remove and return (in order) the last ``count`` jobs handed to ``worker``."""
    unsent = [worker.jobs.pop() for _ in range(count)]
    unsent.reverse()
    return unsent


def split_lost(jobs: list[Job], draining: bool) -> tuple[list[Job], list[Job], list[Job]]:
    """What becomes of a lost (dead, killed) worker's ``jobs``, in order: (failed: the one it
    ran, and any handed on once already; refused: the waiting ones while the server stops;
    again: the waiting ones, marked ``requeued``, to hand to another worker)."""
    failed, refused, again = [], [], []
    for i, job in enumerate(jobs):
        if i > 0 and draining:
            refused.append(job)
        elif i > 0 and not job.requeued:
            job.requeued = True
            again.append(job)
        else:
            failed.append(job)
    return failed, refused, again


def adapt_depths(workers: list[Worker], base: int, waiting: bool) -> None:
    """After a saturated tick's reading (each worker was given all it may hold before it): a
    worker that answered everything while queries waited ran dry within the tick and may hold
    twice as many (cheap queries: a tick's worth of work each), up to 8 x ``base``; one that
    answered less than half of them holds one fewer, down to ``base`` (slow ones: less to
    take back)."""
    for worker in workers:
        held = len(worker.jobs)
        if not held and waiting and worker.state == "idle":
            worker.depth = min(8 * base, 2 * worker.depth)
        elif held > worker.depth // 2 and worker.depth > base:
            worker.depth -= 1

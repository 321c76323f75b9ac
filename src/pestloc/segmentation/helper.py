"""A helper process that refines part of a frame's `nir` candidates on a second core.

Most of `NirSegmenter`'s time goes to its candidates, one after another:
each low-res seed is cut out at full resolution, split, measured and scored
(`NirSegmenter._refine`). That work is small NumPy and OpenCV calls under
Python's global lock, so threads do not run it in parallel (two threads
gained about 10 %); a second process does. `refine_seeds` sends a share of a
frame's seeds to one helper process and refines the rest itself; the
results come back in the seeds' order, so the instances, their features and
scores are the same as one process makes (tested).

- The helper is one ``python -m pestloc.segmentation.helper`` child per
  Python process, shared by every segmenter, started on the first frame
  with enough seeds (`MIN_JOBS`). It takes work once it has started
  (about a second); frames before that run in one process.
- A seed travels as a `SeedJob`: its low-res box and mask and the windows
  of the frame that its refinement reads (a few tens of kB), pickled over
  the child's stdin; the answers come back over its stdout.
- The work is shared out as it goes: the seeds wait costliest first (an
  estimate: the window's area plus a constant); the child holds two chunks
  of them at a time and is sent the next as soon as it answers one (by the
  thread that reads its answers), while this process takes one seed after
  another from the same queue.
- Only a plain `NirSegmenter` is shared (the child rebuilds one from its
  config): a subclass, or an instance with a method replaced, runs in one
  process. A forked copy of the process starts its own helper.
- ``PESTLOC_WORKERS=1`` in the environment (or ``workers=1`` for one
  segmenter) runs everything in one process. If the helper fails (it
  cannot start, it dies, it answers with an error or not within
  `TIMEOUT_S`, or a frame is interrupted here), its share is refined
  locally, a warning says so once, and the process goes on without a
  helper. Each chunk is numbered and its answer carries the number, so no
  answer lands in another frame.

The benchmark (``pestloc bench``, ``benchmarks/bench_nir_speed.py``) gives the
time with and without it.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import pickle
import queue
import subprocess
import sys
import threading
import warnings
from collections import deque
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

MIN_JOBS = 4            # fewer seeds than this: not worth the transfer
TIMEOUT_S = 30.0        # an answer later than this: the helper is given up
JOB_OVERHEAD = 12000.0  # px² added to each job's window area in its cost estimate (~1 ms of work)
DEPTH = 2               # chunks the child holds at a time
FIRST_CHUNK = 0.2       # the child's first chunks: this share of the frame's estimated cost each
NEXT_CHUNK = 0.2        # each later one: this share of the cost still waiting
_PROTOCOL = 5


class SeedJob(NamedTuple):
    """One low-res seed of `NirSegmenter` and the pixels its refinement reads.

    Attributes
    ----------
    box : (int, int, int, int)
        The seed's ``(x, y, w, h)`` in the low-res frame.
    seed_lr : (h, w) ndarray of bool
        Its mask in that box.
    t_min : float
        The darkness that split it off a bigger component (0: none).
    xy : (int, int)
        Full-resolution ``(x, y)`` of the window `grey`.
    grey : ndarray of uint8
        The grey frame's window around the seed.
    xy_lowres : (int, int)
        Low-res ``(x, y)`` of the window `bg`.
    bg : ndarray of uint8
        The low-res background (closing) window covering `grey`.
    """

    box: tuple[int, int, int, int]
    seed_lr: NDArray[np.bool_]
    t_min: float
    xy: tuple[int, int]
    grey: NDArray[np.uint8]
    xy_lowres: tuple[int, int]
    bg: NDArray[np.uint8]


def default_workers() -> int:
    """Processes a segmenter may use: ``PESTLOC_WORKERS`` if set, else 2 when the machine has 2 or more CPUs."""
    env = os.environ.get("PESTLOC_WORKERS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"PESTLOC_WORKERS must be a whole number, got {env!r}") from None
        if n < 1:
            raise ValueError(f"PESTLOC_WORKERS must be at least 1, got {n}")
        return min(n, 2)
    return 2 if (os.cpu_count() or 1) >= 2 else 1


def refine_seeds(segmenter, jobs: list[SeedJob], thr: float, floor: float, collect: bool) -> list[list]:
    """``[segmenter._refine(job, thr, floor, collect) for job in jobs]``, on two processes where it pays."""
    helper = _shared_helper() if segmenter.workers >= 2 and len(jobs) >= MIN_JOBS and _plain(segmenter) else None
    if helper is not None and helper.failed:
        helper.report()                    # once, from this thread
        helper.close(kill=True)
        helper = None
    if helper is None or not helper.ready() or not helper.lock.acquire(blocking=False):
        return [segmenter._refine(j, thr, floor, collect) for j in jobs]
    try:
        return helper.run(segmenter, jobs, thr, floor, collect)
    finally:
        helper.lock.release()


def _plain(segmenter) -> bool:
    """Whether the child's rebuilt segmenter does what `segmenter` does: a `NirSegmenter` itself (no subclass)
    with no method replaced on the instance (a timing wrapper, a test's patch)."""
    from .nir import NirSegmenter
    own = vars(segmenter)
    return type(segmenter) is NirSegmenter and not any(k in own for k, v in vars(NirSegmenter).items() if callable(v))


def job_costs(jobs: list[SeedJob]) -> list[float]:
    """Estimated cost of each job: its full-resolution window's area plus `JOB_OVERHEAD` (a fit to timings)."""
    return [float(j.grey.shape[0] * j.grey.shape[1]) + JOB_OVERHEAD for j in jobs]


def take_chunk(pending: deque, cost: list[float], budget: float) -> list[int]:
    """Take jobs from the front of `pending` (costliest first) while their cost stays within `budget`; at least one.

    >>> q = deque([4, 2, 0, 1, 3])
    >>> take_chunk(q, [1.0, 1.0, 3.0, 1.0, 5.0], 6.0), list(q)
    ([4], [2, 0, 1, 3])
    >>> take_chunk(q, [1.0, 1.0, 3.0, 1.0, 5.0], 5.0), list(q)
    ([2, 0, 1], [3])
    """
    chunk: list[int] = []
    spent = 0.0
    while pending and (not chunk or spent + cost[pending[0]] <= budget):
        i = pending.popleft()
        chunk.append(i)
        spent += cost[i]
    return chunk


# ------------------------------------------------------------------ the parent's side
class _Helper:
    """The child process and the two threads that write to it and read its answers."""

    def __init__(self) -> None:
        self.lock = threading.Lock()       # one frame at a time shares the child
        self.failed = False
        self._ready = threading.Event()
        self._outbox: queue.Queue = queue.Queue()
        self._run: _Run | None = None      # the frame being shared (answers go to it)
        self._serial = 0                   # numbers the chunks sent; the child answers with the number
        self._known: set[str] = set()      # segmenter keys the child holds
        self._warned = False
        self.why = ""
        self.jobs_done = 0                 # seeds refined by the child
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])        # the folder holding the pestloc package
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["PESTLOC_WORKERS"] = "1"                           # the child starts no helper of its own
        self._proc = subprocess.Popen([sys.executable, "-P", "-m", "pestloc.segmentation.helper"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
        self.pid = os.getpid()             # a forked copy of this process has no threads for it (`_shared_helper`)
        threading.Thread(target=self._read, name="pestloc-helper-reader", daemon=True).start()
        self._writer = threading.Thread(target=self._write, name="pestloc-helper-writer", daemon=True)
        self._writer.start()

    # the threads: neither holds a run's lock while it waits on a pipe
    def _read(self) -> None:
        try:
            while True:
                msg = pickle.load(self._proc.stdout)
                if msg == "ready":
                    self._ready.set()
                    continue
                run = self._run
                if run is not None:
                    run.answered(*msg)
        except Exception:                  # EOF: the child has gone
            self.fail("stopped" if self._ready.is_set() else "could not start")
            self._ready.set()              # `wait_until_ready` returns (False: `failed`)
            run = self._run
            if run is not None:
                run.answered(None, "dead", None)

    def _write(self) -> None:
        while True:
            msg = self._outbox.get()
            if msg is None:                # `close`: the child reads EOF and returns
                try:
                    self._proc.stdin.close()
                except OSError:
                    pass
                return
            try:
                pickle.dump(msg, self._proc.stdin, protocol=_PROTOCOL)
                self._proc.stdin.flush()
            except (OSError, ValueError):
                self.fail("could not be reached")
                run = self._run
                if run is not None:
                    run.answered(None, "dead", None)
                try:
                    self._proc.stdin.close()
                except (OSError, ValueError):
                    pass
                return

    def ready(self) -> bool:
        return self._ready.is_set() and not self.failed

    def fail(self, why: str) -> None:
        """Stop using the child; `report` warns about it."""
        if not self.failed:
            self.failed, self.why = True, why

    def report(self) -> None:
        """One warning (the first time) that the child has failed, and why."""
        with _HELPER_LOCK:
            first = self.failed and not self._warned
            self._warned = self._warned or first
        if first:
            warnings.warn(f"pestloc: the segmentation helper process {self.why}; refining in one process "
                          "from now on", RuntimeWarning, stacklevel=3)

    def run(self, segmenter, jobs, thr, floor, collect) -> list[list]:
        key, blob = _segmenter_key(segmenter)
        run = _Run(self, segmenter, jobs, thr, floor, collect, key, None if key in self._known else blob)
        self._run = run
        try:
            out = run.go()
        except BaseException:              # an interrupted frame: its chunks' answers must not reach the next
            self.fail("was interrupted")
            self.close(kill=True)
            raise
        finally:
            self._run = None
        if run.sent_any:
            self._known.add(key)
        return out

    def send(self, msg) -> int:
        """Queue a ``refine`` message for the child; returns its number (the child's answer carries it)."""
        self._serial += 1
        self._outbox.put((self._serial, *msg))
        return self._serial

    def close(self, kill: bool = False) -> None:
        """End the child (the writer closes its stdin: it returns; or killed) and the threads, close the pipes."""
        proc = self._proc
        if proc.poll() is None or not proc.stdin.closed:
            if kill:
                proc.kill()
            self._outbox.put(None)
            if not self._writer.is_alive():
                try:
                    proc.stdin.close()
                except OSError:
                    pass
            try:
                proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        try:
            proc.stdout.close()
        except Exception:
            pass


class _Run:
    """One frame's jobs shared between this process and the child.

    The jobs wait in `pending`, costliest first. The child holds up to
    `DEPTH` chunks; each answer (on the reader thread) stores its results
    and sends the next chunk of the jobs still waiting, so the child does
    not wait on this process. This process takes one job after another from
    the same queue; at the end it waits for the child's chunks. On a
    failure the child's chunks go back into the queue.
    """

    def __init__(self, helper, segmenter, jobs, thr, floor, collect, key, blob) -> None:
        self.helper, self.segmenter, self.jobs = helper, segmenter, jobs
        self.args = (thr, floor, collect)
        self.key, self.blob = key, blob
        self.cost = job_costs(jobs)
        self.pending = deque(sorted(range(len(jobs)), key=lambda i: -self.cost[i]))
        self.out: list[Any] = [None] * len(jobs)
        self.sent: deque[tuple[int, list[int]]] = deque()       # (message number, chunk), in order
        self.sent_any = False
        self.failure: str | None = None
        self.cond = threading.Condition()

    def _send_next(self, budget: float) -> None:            # with `cond` held
        chunk = take_chunk(self.pending, self.cost, budget)
        if not chunk:
            return
        n = self.helper.send(("refine", self.key, None if self.sent_any else self.blob,
                              [self.jobs[i] for i in chunk], *self.args))
        self.sent_any = True
        self.sent.append((n, chunk))

    def answered(self, number: int | None, status: str, answer) -> None:
        """An answer of the child (reader thread), to message `number`: ``"ok"`` with the results, ``"error"``
        with a text; or ``(None, "dead", None)``: the child has gone. Answers to other frames are ignored."""
        with self.cond:
            if not self.sent or number is not None and number != self.sent[0][0]:
                return
            if status == "ok" and len(answer) != len(self.sent[0][1]):
                status, answer = "error", f"{len(answer)} answers to {len(self.sent[0][1])} jobs"
            if status == "ok":
                _, chunk = self.sent.popleft()
                for i, found in zip(chunk, answer):
                    self.out[i] = found
                self.helper.jobs_done += len(chunk)
                if not self.helper.failed:
                    while self.pending and len(self.sent) < DEPTH:
                        self._send_next(NEXT_CHUNK * sum(self.cost[j] for j in self.pending))
            else:
                self.failure = "stopped" if status == "dead" else f"failed ({answer})"
                self._take_back()
            self.cond.notify_all()

    def _take_back(self) -> None:                             # with `cond` held
        for _, chunk in self.sent:
            self.pending.extend(chunk)
        self.sent.clear()

    def go(self) -> list[list]:
        seg, (thr, floor, collect) = self.segmenter, self.args
        with self.cond:
            total = sum(self.cost)
            for _ in range(DEPTH):
                self._send_next(FIRST_CHUNK * total)
        while True:
            with self.cond:
                if not self.pending:
                    break
                i = self.pending.popleft()
            self.out[i] = seg._refine(self.jobs[i], thr, floor, collect)
        with self.cond:
            if self.sent and not self.cond.wait_for(lambda: not self.sent, timeout=TIMEOUT_S):
                self.failure = f"did not answer in {TIMEOUT_S:g} s"
                self._take_back()
            left = list(self.pending)
            self.pending.clear()
        if self.failure is not None:
            self.helper.fail(self.failure)
            self.helper.close(kill=True)
            self.helper.report()
        for i in left:                                        # the child's share, back from a failure
            self.out[i] = seg._refine(self.jobs[i], thr, floor, collect)
        return self.out


_HELPER: _Helper | None = None
_HELPER_LOCK = threading.Lock()


def _shared_helper() -> _Helper | _Failed:
    """This process's helper, started on first use (and anew in a forked copy of the process)."""
    global _HELPER
    with _HELPER_LOCK:
        if _HELPER is None or getattr(_HELPER, "pid", os.getpid()) != os.getpid():
            try:
                _HELPER = _Helper()
            except OSError as e:
                _HELPER = _Failed(f"could not start ({e})")
        return _HELPER


def status() -> dict[str, Any]:
    """This process's helper: ``workers`` (the default), ``started``, ``ready``, ``failed`` and ``jobs``
    (seeds the helper has refined)."""
    h = _HELPER
    return {"workers": default_workers(), "started": h is not None, "ready": bool(h is not None and not h.failed
                                                                                  and h._ready.is_set()),
            "failed": bool(h is not None and h.failed), "jobs": getattr(h, "jobs_done", 0)}


def shutdown() -> None:
    """End this process's helper; the next frame that can use one starts a new one."""
    global _HELPER
    with _HELPER_LOCK:
        h, _HELPER = _HELPER, None
    if isinstance(h, _Helper):
        h.close()


@atexit.register
def _close_at_exit() -> None:
    h = _HELPER
    if isinstance(h, _Helper) and h.pid == os.getpid():
        h.close()


def wait_until_ready(timeout_s: float = 60.0) -> bool:
    """Start this process's helper (if not yet) and wait until it takes work; False if it cannot."""
    helper = _shared_helper()
    return not helper.failed and helper._ready.wait(timeout_s) and not helper.failed


class _Failed:
    """A helper that could not start (`_shared_helper`)."""

    def __init__(self, why: str) -> None:
        self.failed, self.why, self._warned = True, why, False

    report = _Helper.report


def _segmenter_key(segmenter) -> tuple[str, bytes]:
    """A digest of what the child needs to rebuild `segmenter` (config and ``keep_all``), and those bytes."""
    cached = getattr(segmenter, "_helper_key", None)
    if cached is not None and cached[0] is segmenter.config and cached[1] == segmenter.keep_all:
        return cached[2], cached[3]
    blob = pickle.dumps((segmenter.config, segmenter.keep_all), protocol=_PROTOCOL)
    key = hashlib.sha1(blob).hexdigest()
    segmenter._helper_key = (segmenter.config, segmenter.keep_all, key, blob)
    return key, blob


# ------------------------------------------------------------------ the child's side
def _serve() -> None:
    """The child's loop: rebuild segmenters from their configs, refine the jobs sent, answer in order."""
    from dataclasses import replace

    import cv2

    from .nir import NirSegmenter
    cv2.setNumThreads(1)                 # one core for this process; the parent keeps the other
    stdin = sys.stdin.buffer
    stdout = os.fdopen(os.dup(1), "wb")  # the answers; whatever else writes to fd 1 goes to stderr
    os.dup2(2, 1)
    segmenters: dict[str, NirSegmenter] = {}
    pickle.dump("ready", stdout, protocol=_PROTOCOL)
    stdout.flush()
    while True:
        try:
            msg = pickle.load(stdin)
        except EOFError:
            return                        # the parent has gone
        number, _, key, blob, jobs, thr, floor, collect = msg
        try:
            if blob is not None:
                config, keep_all = pickle.loads(blob)
                segmenters[key] = NirSegmenter(replace(config, edge_refiner=None), keep_all=keep_all, workers=1)
            seg = segmenters[key]
            reply = ("ok", [seg._refine(j, thr, floor, collect) for j in jobs])
        except Exception as e:            # the parent redoes the share and reports it
            reply = ("error", f"{type(e).__name__}: {e}")
        pickle.dump((number, *reply), stdout, protocol=_PROTOCOL)
        stdout.flush()


if __name__ == "__main__":
    _serve()

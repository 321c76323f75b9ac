"""A helper process on the second core: it takes part of a frame's per-candidate work.

Two stages of a frame spend their time on many small, independent jobs:
`nir` refines each low-res seed at full resolution and grows the cut ends
of each accepted instance (`pestloc.segmentation.seed_jobs`), and the
`Locator` finds each instance's strike point and matches and triangulates
each target (`pestloc.match_jobs`). Each job is small NumPy and
OpenCV calls under Python's global lock, so threads do not run them in
parallel (two threads gained about 10 % on `nir`); a second process does.
`run_shared` sends part of a list of jobs to one child process and does the
rest itself; the results come back in the jobs' order, so the outcome is
the same as one process makes (tested).

- The child is one ``python -P -m pestloc.helper`` per Python process,
  shared by every segmenter and locator, started on the first frame with
  enough jobs. It takes work once it has started and warmed up (about 1.5 s); frames
  before that run in one process.
- A job travels pickled over the child's stdin with what it reads (a seed
  and its windows of the frame, an accepted instance and the window its
  ends grow in, an instance whose strike point is wanted, a target and its
  rectified crops); the answers come back over its stdout. The objects
  that do the work (a segmenter, a locator) are rebuilt in the child from
  their configuration, sent once (`owner_key`). A chunk during which the
  child would warn is answered None (done here, where the warning shows).
- The work is shared out as it goes: the jobs wait costliest first (each
  kind estimates its jobs' cost); the child holds two chunks of them at a
  time and is sent the next as soon as it answers one (by the thread that
  reads its answers), while this process takes one job after another from
  the same queue. A job the child cannot do (an answer of None) is done
  here. When this process has nothing left to do while the child still
  holds chunks (a child slowed by other load), it waits for the child's
  last chunk at most `STEAL_AFTER` times as long as that chunk would take
  here (its own time per unit of cost in this frame), then does the rest of
  the child's chunks itself; the child's late answers are ignored, and the
  next frames run here until the child has answered them all. This bounds
  what a slow child costs a frame.
- ``PESTLOC_WORKERS=1`` in the environment (or ``workers=1`` for one
  segmenter or locator) runs everything in one process. If the helper fails
  (it cannot start, it dies, it answers with an error or not within
  `TIMEOUT_S`, or a frame is interrupted here), its share is done locally,
  a warning says so once, and the process goes on without a helper. Each
  chunk is numbered and its answer carries the number, so no answer lands
  in another frame. A forked copy of the process starts its own helper.

The benchmarks (``pestloc bench``, ``benchmarks/bench_nir_speed.py``) give the
time with and without it.
"""

from __future__ import annotations

import atexit
import hashlib
import math
import os
import pickle
import queue
import subprocess
import sys
import threading
import time
import warnings
from collections import deque
from pathlib import Path
from importlib import import_module
from typing import Any, Callable

from .errors import InputError

TIMEOUT_S = 30.0        # an answer later than this: the helper is given up
DEPTH = 2               # chunks the child holds at a time
FIRST_CHUNK = 0.2       # the child's first chunks: this share of the frame's estimated cost each
NEXT_CHUNK = 0.2        # each later one: this share of the cost still waiting
STEAL_AFTER = 2.0       # wait for the child's last chunk this many times its time here (at least
STEAL_MIN_S = 0.02      # this long) before doing it here; inf: never (wait up to TIMEOUT_S)
_PROTOCOL = 5


def default_workers() -> int:
    """Processes a segmenter or locator may use: ``PESTLOC_WORKERS`` if set (at most 2 count), else 2 when the
    machine has 2 or more CPUs."""
    env = os.environ.get("PESTLOC_WORKERS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise InputError(f"PESTLOC_WORKERS must be a whole number, got {env!r}") from None
        if n < 1:
            raise InputError(f"PESTLOC_WORKERS must be at least 1, got {n}")
        return min(n, 2)
    return 2 if (os.cpu_count() or 1) >= 2 else 1


# the job kinds: kind -> "module:function" that the child runs on a chunk (`_serve`)
HANDLERS = {"refine": "pestloc.segmentation.seed_jobs:serve",
            "grow": "pestloc.segmentation.seed_jobs:serve_grow",
            "match": "pestloc.match_jobs:serve",
            "strike": "pestloc.match_jobs:serve_strike",
            "echo": "pestloc.helper:serve_echo"}


def run_shared(kind: str, owner_key: tuple[str, bytes], jobs: list, costs: list[float],
               local: Callable[[int], Any], args: tuple = (), *, workers: int = 2, min_jobs: int = 2) -> list:
    """``[local(i) for i in range(len(jobs))]``, part of it done by the child where it pays.

    Parameters
    ----------
    kind : str
        A key of `HANDLERS`: the child runs ``handler(state, key, blob, chunk, *args)`` on its chunks and
        answers one result per job (None: do it here).
    owner_key : (str, bytes)
        A digest of what the handler needs to rebuild the object doing the work, and those bytes (sent
        the first time the child sees the digest).
    jobs : list
        Picklable jobs; `local(i)` does job i here, with the same result.
    costs : list of float
        An estimate of each job's cost (only the order and the ratios matter).
    workers, min_jobs : int
        One worker, or fewer jobs than `min_jobs`: everything here.
    """
    helper = _shared_helper() if workers >= 2 and len(jobs) >= max(min_jobs, 1) else None
    if helper is not None and helper.failed:
        helper.report()                    # once, from this thread
        helper.close(kill=True)
        helper = None
    if helper is None or not helper.ready() or not helper.lock.acquire(blocking=False):
        return [local(i) for i in range(len(jobs))]
    try:                                   # (stale only under the lock: no other thread's frame is using it)
        if helper.stale():
            helper.fail(f"did not answer in {TIMEOUT_S:g} s")
            helper.report()
            helper.close(kill=True)
        if helper.failed or helper.busy():
            # (a child still busy with chunks of earlier frames that were done here: this frame is done here too)
            return [local(i) for i in range(len(jobs))]
        return helper.run(kind, owner_key, jobs, costs, local, args)
    finally:
        helper.lock.release()


def owner_key(obj) -> tuple[str, bytes]:
    """``(digest, pickled obj)`` for `run_shared`."""
    blob = pickle.dumps(obj, protocol=_PROTOCOL)
    return hashlib.sha1(blob).hexdigest(), blob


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
        self._known: set[str] = set()      # owner keys the child holds
        self.unanswered: dict[int, float] = {}   # message number -> when it was sent (`stale`)
        self._unanswered_lock = threading.Lock()   # the reader thread pops it, a frame adds to it
        self._warned = False
        self.why = ""
        self.jobs_done: dict[str, int] = {}   # jobs done by the child, per kind
        self.jobs_back = 0                 # jobs it answered None to (done here)
        self.jobs_stolen = 0               # jobs of its chunks done here because it was late
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])        # the folder holding the pestloc package
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["PESTLOC_WORKERS"] = "1"                           # the child starts no helper of its own
        self._proc = subprocess.Popen([sys.executable, "-P", "-m", "pestloc.helper"], stdin=subprocess.PIPE,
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
                if isinstance(msg, tuple) and msg and msg[0] == "ready":
                    if msg[1] != str(Path(__file__).resolve().parent):
                        self.fail(f"runs another copy of pestloc ({msg[1]})")
                        self.close(kill=True)
                    self._ready.set()
                    continue
                with self._unanswered_lock:
                    self.unanswered.pop(msg[0], None)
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
                self._proc.stdin.write(msg)
                self._proc.stdin.flush()
            except Exception:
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

    def stale(self) -> bool:
        """Whether a chunk sent more than `TIMEOUT_S` ago is still unanswered (one that a frame did itself
        and left behind, see `_Run.go`): the child is stuck."""
        with self._unanswered_lock:
            oldest = min(self.unanswered.values(), default=None)
        return oldest is not None and time.perf_counter() - oldest > TIMEOUT_S

    def busy(self) -> bool:
        """Whether any chunk sent is still unanswered."""
        with self._unanswered_lock:
            return bool(self.unanswered)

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
            warnings.warn(f"pestloc: the helper process {self.why}; working in one process from now on",
                          RuntimeWarning, stacklevel=3)

    def run(self, kind, owner, jobs, costs, local, args) -> list:
        key, blob = owner
        run = _Run(self, kind, jobs, costs, local, args, key, None if key in self._known else blob)
        self._run = run
        try:
            out = run.go()
        except Exception:                  # a job's own error (one process would raise it too): the child's
            if not run.drain():            # chunks are answered first, so that none reaches the next frame
                self.fail("was interrupted")
                self.close(kill=True)
            raise
        except BaseException:              # Ctrl-C: its chunks' answers must not reach the next frame
            self.fail("was interrupted")
            self.close(kill=True)
            raise
        finally:
            self._run = None
        if run.sent_any:
            self._known.add(key)
        return out

    def send(self, msg) -> int:
        """Pickle a message for the child (here: a job that cannot be pickled raises here) and queue it;
        returns its number (the child's answer carries it)."""
        data = pickle.dumps((self._serial + 1, *msg), protocol=_PROTOCOL)
        self._serial += 1
        with self._unanswered_lock:
            self.unanswered[self._serial] = time.perf_counter()
        self._outbox.put(data)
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
    the same queue; at the end it waits for the child's last chunk at most
    `STEAL_AFTER` times as long as it would take here (at least
    `STEAL_MIN_S`), and then does it and the child's other chunks itself
    (*steals* them; an answer to a stolen chunk still counts for its jobs
    not yet begun here). On a failure the child's chunks go back into the
    queue.
    """

    def __init__(self, helper, kind, jobs, costs, local, args, key, blob) -> None:
        self.helper, self.kind, self.jobs, self.local = helper, kind, jobs, local
        self.args = tuple(args)
        self.key, self.blob = key, blob
        self.cost = list(costs)
        self.pending = deque(sorted(range(len(jobs)), key=lambda i: -self.cost[i]))
        self.out: list[Any] = [None] * len(jobs)
        self.sent: deque[tuple[int, list[int]]] = deque()       # (message number, chunk), in order
        self.back: deque[int] = deque()                          # jobs the child handed back (or late)
        self.stolen: set[int] = set()                            # message numbers of chunks done here
        self.local_s = 0.0                                       # this process's time on its jobs,
        self.local_cost = 0.0                                    # and their cost
        self.sent_any = False
        self.failure: str | None = None
        self.cond = threading.Condition()

    def _send_next(self, budget: float) -> bool:            # with `cond` held
        """Send the child the next chunk, unless the child already holds more work than this process would
        have left: the chunk would then end later there than here (two jobs: one each, not both to the
        child while this process waits)."""
        chunk = take_chunk(self.pending, self.cost, budget)
        if not chunk:
            return False
        held = sum(self.cost[i] for _, ch in self.sent for i in ch)
        if held > sum(self.cost[i] for i in self.pending):
            self.pending.extendleft(reversed(chunk))
            return False
        try:
            n = self.helper.send((self.kind, self.key, None if self.sent_any else self.blob,
                                  [self.jobs[i] for i in chunk], *self.args))
        except Exception:                  # a job that cannot be pickled: this chunk is done here
            self.back.extend(chunk)
            return False
        self.sent_any = True
        self.sent.append((n, chunk))
        return True

    def answered(self, number: int | None, status: str, answer) -> None:
        """An answer of the child (reader thread), to message `number`: ``"ok"`` with the results, ``"error"``
        with a text; or ``(None, "dead", None)``: the child has gone. Answers to other frames are ignored."""
        with self.cond:
            if not self.sent or number is not None and number != self.sent[0][0]:
                return
            if status == "ok" and len(answer) != len(self.sent[0][1]):
                status, answer = "error", f"{len(answer)} answers to {len(self.sent[0][1])} jobs"
            if status == "ok":
                n, chunk = self.sent.popleft()
                for i, found in zip(chunk, answer):
                    if n in self.stolen:              # done here: its jobs not yet begun are taken from the child
                        if found is not None and i in self.back:
                            self.back.remove(i)
                            self.out[i] = found
                            self.helper.jobs_stolen -= 1
                            self._count_done()
                        continue
                    if found is None:
                        self.back.append(i)           # the child could not: done here
                        self.helper.jobs_back += 1
                    else:
                        self.out[i] = found
                        self._count_done()
                if not self.helper.failed:
                    while self.pending and len(self.sent) < DEPTH:
                        if not self._send_next(NEXT_CHUNK * sum(self.cost[j] for j in self.pending)):
                            break
            elif status == "error" and self.sent[0][0] in self.stolen:
                self.sent.popleft()                   # done here anyway (its error, if any, is raised here)
            else:
                self.failure = "stopped" if status == "dead" else f"failed ({answer})"
                self._take_back()
            self.cond.notify_all()

    def _count_done(self) -> None:                            # with `cond` held: one job done by the child
        done = self.helper.jobs_done
        done[self.kind] = done.get(self.kind, 0) + 1

    def _take_back(self) -> None:                             # with `cond` held
        for n, chunk in self.sent:
            if n not in self.stolen:
                self.pending.extend(chunk)
        self.sent.clear()

    def _live(self) -> list[tuple[int, list[int]]]:          # with `cond` held: the chunks not stolen
        return [(n, ch) for n, ch in self.sent if n not in self.stolen]

    def _steal(self, chunk_number: int, chunk: list[int]) -> None:   # with `cond` held
        self.stolen.add(chunk_number)
        self.back.extend(chunk)
        self.helper.jobs_stolen += len(chunk)

    def drain(self) -> bool:
        """Send nothing more and wait (at most `TIMEOUT_S`) until the child has answered every chunk it holds
        that was not done here; whether it did."""
        with self.cond:
            self.pending.clear()
            return self.cond.wait_for(lambda: not self._live(), timeout=TIMEOUT_S)

    def _wait_for_child(self) -> None:                       # with `cond` held, nothing else to do here
        """Wait for the child's last live chunk `STEAL_AFTER` times as long as it would take here, then steal
        it (at once if the child was late before in this frame); with no measure of this process's speed yet,
        or stealing off, wait up to `TIMEOUT_S` (then the helper is given up)."""
        n, chunk = self._live()[-1]
        if self.stolen:                                       # late once in this frame: do the rest here
            self._steal(n, chunk)
            return
        wait = float("inf")
        if self.local_cost > 0 and math.isfinite(STEAL_AFTER):
            here = self.local_s / self.local_cost * sum(self.cost[i] for i in chunk)
            wait = max(STEAL_AFTER * here, STEAL_MIN_S)
        if wait < TIMEOUT_S:
            if not self.cond.wait_for(lambda: self.back or all(m != n for m, _ in self.sent), timeout=wait):
                self._steal(n, chunk)
        elif not self.cond.wait_for(lambda: not self._live() or self.back, timeout=TIMEOUT_S):
            self.failure = f"did not answer in {TIMEOUT_S:g} s"
            self._take_back()

    def go(self) -> list:
        with self.cond:
            total = sum(self.cost)
            for _ in range(DEPTH):
                if not self._send_next(FIRST_CHUNK * total):
                    break
        while True:
            with self.cond:
                if self.back:                                 # handed back by the child: here, never resent
                    i = self.back.popleft()
                elif self.pending:
                    i = self.pending.popleft()
                elif self._live():                            # the child's last chunks
                    self._wait_for_child()
                    continue
                else:
                    break
            t = time.perf_counter()
            self.out[i] = self.local(i)
            with self.cond:
                self.local_s += time.perf_counter() - t
                self.local_cost += self.cost[i]
        if self.failure is not None:
            self.helper.fail(self.failure)
            self.helper.close(kill=True)
            self.helper.report()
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
    """This process's helper: ``workers`` (the default), ``started``, ``ready``, ``failed``, and the jobs
    the child has done (``jobs``, and per kind ``jobs_by_kind``), handed back (``jobs_back``) and was too late
    for (``jobs_stolen``: done here)."""
    h = _HELPER
    by_kind = dict(getattr(h, "jobs_done", {}))
    return {"workers": default_workers(), "started": h is not None,
            "ready": bool(h is not None and not h.failed and h._ready.is_set()),
            "failed": bool(h is not None and h.failed), "jobs": sum(by_kind.values()), "jobs_by_kind": by_kind,
            "jobs_back": getattr(h, "jobs_back", 0), "jobs_stolen": getattr(h, "jobs_stolen", 0)}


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


def wait_until_ready(timeout_s: float = 180.0) -> bool:
    """Start this process's helper (if not yet) and wait until it takes work; False if it cannot."""
    helper = _shared_helper()
    return not helper.failed and helper._ready.wait(timeout_s) and not helper.failed


class _Failed:
    """A helper that could not start (`_shared_helper`)."""

    def __init__(self, why: str) -> None:
        self.failed, self.why, self._warned = True, why, False

    report = _Helper.report


# ------------------------------------------------------------------ the child's side
def _serve() -> None:
    """The child's loop: run each chunk with its kind's handler, answer in order (with the chunk's number)."""
    import cv2
    cv2.setNumThreads(1)                 # one core for this process; the parent keeps the other
    stdin = sys.stdin.buffer
    stdout = os.fdopen(os.dup(1), "wb")  # the answers; whatever else writes to fd 1 goes to stderr
    os.dup2(2, 1)
    states: dict[str, dict] = {}         # per kind: what its handler keeps between chunks
    _warm_up()
    pickle.dump(("ready", str(Path(__file__).resolve().parent)), stdout, protocol=_PROTOCOL)
    stdout.flush()
    while True:
        try:
            msg = pickle.load(stdin)
        except EOFError:
            return                        # the parent has gone
        number, kind, key, blob, jobs, *args = msg
        try:
            mod, fn = HANDLERS[kind].split(":")
            with warnings.catch_warnings(record=True) as caught:   # the child's filters: Python's defaults
                reply = ("ok", getattr(import_module(mod), fn)(states.setdefault(kind, {}), key, blob, jobs, *args))
            if caught:                    # a warning would be lost here: the parent redoes the chunk and warns
                reply = ("ok", [None] * len(jobs))
        except Exception as e:            # the parent redoes the chunk and reports it
            reply = ("error", f"{type(e).__name__}: {e}")
        pickle.dump((number, *reply), stdout, protocol=_PROTOCOL)
        stdout.flush()


def _warm_up() -> None:
    """Before the child says it is ready: import the handlers and run one full frame holding a single drawn
    body through `nir` and the locator, so that the first chunks do not wait on imports and on loading
    compiled kernels (the parent works alone until then)."""
    try:
        import numpy as np
        from .pipeline import Locator
        from .rectification import StereoRig
        from .strike import strike_point
        from .synthetic import default_calibration
        for spec in HANDLERS.values():
            import_module(spec.split(":")[0])
        cal = default_calibration(rng=0)
        w, h = cal.image_size_wh
        left = np.full((h, w), 170, np.uint8)
        right = left.copy()
        for k in range(12):                          # a banded body, 250 px of disparity apart
            left[1000:1012, 1400 + 10 * k:1406 + 10 * k] = 60
            right[1000:1012, 1150 + 10 * k:1156 + 10 * k] = 60
        Locator(StereoRig.from_calibration(cal, warn=False), workers=1).locate(left, right)
        bar = np.zeros((20, 80), bool)
        bar[7:13, 5:75] = True
        strike_point(bar)
    except Exception:                                # a warm-up only: the chunks work without it
        pass


def serve_echo(state: dict, key: str, blob: bytes | None, jobs: list, delay_s: float = 0.0,
               warn: bool = False) -> list:
    """The ``"echo"`` kind (a check of the helper itself): each job back unchanged, after `delay_s`
    seconds; with `warn`, a warning too."""
    time.sleep(delay_s)
    if warn:
        warnings.warn("echo", UserWarning)
    return list(jobs)


if __name__ == "__main__":
    _serve()

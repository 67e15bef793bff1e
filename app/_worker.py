"""A daemon thread that computes the newest submitted job: :class:`LatestJobWorker`.

The preview and the race/many-starts batches share this shape: the loop submits jobs tagged
with a generation number, a newer job replaces a pending one, and a running job polls
:meth:`LatestJobWorker._stale` between samples to abandon itself when superseded.

:class:`FrameGate` gives the simulation loop priority over these workers. CPython runs one
thread at a time (the GIL), and a thread that waits for a lock, a socket or a timer must win
the GIL back when it resumes, which takes up to ``sys.getswitchinterval()`` (5 ms) while a
compute-bound worker holds it. A frame does this many times, so under a stream of tuning
changes (every change restarts the preview) frames took 0.1-0.5 s. Workers therefore wait,
between two samples, while the loop is inside a frame, and on Linux they run at a lower OS
priority (:func:`background_priority`), so that when the cores are busy the loop and viser's
event loop get one first.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import os
import sys
import threading
from typing import Generic, Iterator, Protocol, TypeVar

_log = logging.getLogger(__name__)


class _Job(Protocol):
    generation: int


J = TypeVar("J", bound=_Job)

#: Longest a worker waits for one frame (s): a stuck frame must not stop the workers.
MAX_YIELD_S = 0.05
#: How much lower than the server's own threads the workers run (``nice`` steps).
WORKER_NICE = 5


def background_priority(increment: int = WORKER_NICE) -> bool:
    """Lower the calling thread's CPU priority by ``increment`` nice steps.

    Linux only (a thread is a task there, with its own nice value); elsewhere, or when the
    system refuses, nothing changes. Lowering needs no privilege.

    Args:
        increment: Nice steps (0-19).

    Returns:
        True when the priority was lowered.
    """
    if not sys.platform.startswith("linux") or not hasattr(os, "setpriority"):
        return False
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + increment))
    except OSError:
        return False
    return True


class FrameGate:
    """Lets background workers step aside while the loop computes and renders a frame.

    The loop wraps each iteration in :meth:`frame`; workers call :meth:`yield_to_frame`
    between two samples (cheap when no frame is in progress).
    """

    def __init__(self) -> None:
        self._idle = threading.Event()
        self._idle.set()

    @contextlib.contextmanager
    def frame(self) -> Iterator[None]:
        """Context of one loop iteration (loop thread only)."""
        self._idle.clear()
        try:
            yield
        finally:
            self._idle.set()

    def yield_to_frame(self, timeout: float = MAX_YIELD_S) -> None:
        """Wait until no frame is in progress, at most ``timeout`` seconds."""
        self._idle.wait(timeout)


class LatestJobWorker(abc.ABC, Generic[J]):
    """Runs :meth:`_compute` for the newest job in a daemon thread.

    Args:
        name: Thread name.
        gate: Wait, between samples, while the loop renders a frame (see :class:`FrameGate`).
    """

    def __init__(self, name: str, gate: FrameGate | None = None) -> None:
        self._gate = gate
        self._cond = threading.Condition()
        self._job: J | None = None
        self._latest = -1
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: J) -> None:
        """Replace any pending job; a running older one stops at its next sample."""
        with self._cond:
            self._job = job
            self._latest = job.generation
            self._cond.notify()

    def cancel(self, generation: int) -> None:
        """Abandon everything up to ``generation`` (the loop stopped the view)."""
        with self._cond:
            self._job = None
            self._latest = generation

    def stop(self) -> None:
        """End the thread."""
        with self._cond:
            self._stopped = True
            self._latest = -2
            self._cond.notify()
        self._thread.join(timeout=5.0)

    def _stale(self, generation: int) -> bool:
        """Between two samples: let a frame in progress finish, then say whether a newer
        job superseded ``generation``."""
        if self._gate is not None:
            self._gate.yield_to_frame()
        return self._latest != generation  # a plain read: the GIL makes it atomic

    def _run(self) -> None:
        background_priority()
        while True:
            with self._cond:
                while self._job is None and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    return
                job, self._job = self._job, None
            try:
                self._compute(job)
            except Exception as exc:  # noqa: BLE001 - report, never kill the worker
                _log.exception("%s failed", self._thread.name)
                self._failed(job, exc)

    @abc.abstractmethod
    def _compute(self, job: J) -> None:
        """Compute ``job``, polling :meth:`_stale` between samples."""

    def _failed(self, job: J, exc: Exception) -> None:
        """Called after ``_compute`` raised (already logged)."""

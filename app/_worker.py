"""A daemon thread that computes the newest submitted job: :class:`LatestJobWorker`.

The preview and the race/many-starts batches share this shape: the loop submits jobs tagged
with a generation number, a newer job replaces a pending one, and a running job polls
:meth:`LatestJobWorker._stale` between samples to abandon itself when superseded.
"""

from __future__ import annotations

import abc
import logging
import threading
from typing import Generic, Protocol, TypeVar

_log = logging.getLogger(__name__)


class _Job(Protocol):
    generation: int


J = TypeVar("J", bound=_Job)


class LatestJobWorker(abc.ABC, Generic[J]):
    """Runs :meth:`_compute` for the newest job in a daemon thread.

    Args:
        name: Thread name.
    """

    def __init__(self, name: str) -> None:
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
        return self._latest != generation  # a plain read: the GIL makes it atomic

    def _run(self) -> None:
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

"""A guard for a thread-safety bug in viser 1.1's message buffers.

``AsyncMessageBuffer.push`` (``viser/infra/_async_message_buffer.py``) calls
``message_event.set()`` on an :class:`asyncio.Event` from whatever thread queues the message,
here the simulation loop. ``asyncio.Event.set`` iterates the event's waiter deque, while
viser's event-loop thread adds and removes waiters on it (every tab's window task waits on
the broadcast buffer's event). When the GIL switches threads in the middle of that
iteration and a tab's task removes its waiter, ``set`` raises ``RuntimeError: deque mutated
during iteration`` in the loop thread, which aborts the rest of that frame. The full load test
(``tests/test_load.py``, 60 s) hit it about once a run once the loop rendered at full rate.

The message itself is already buffered when the error is raised, and the event loop is woken
thread-safely afterwards (``call_soon_threadsafe``, or at the end of ``server.atomic()``), so
iterating over a snapshot of the waiters is enough: :class:`SnapshotDeque` copies itself in
one C call (atomic under the GIL) before iterating. :func:`guard_message_events` installs it
on the broadcast buffer and on every tab's own buffer (notifications and downloads are queued
there from other threads).
"""

from __future__ import annotations

import asyncio
import collections
import logging
from typing import Any, Iterator

import viser

__all__ = ["SnapshotDeque", "guard_event", "guard_message_events"]

_log = logging.getLogger(__name__)


class SnapshotDeque(collections.deque):  # type: ignore[type-arg]
    """A deque whose iteration walks a copy taken in one step, so that another thread may
    append or remove meanwhile."""

    def __iter__(self) -> Iterator[Any]:
        return iter(list(super().__iter__()))


def guard_event(event: asyncio.Event) -> bool:
    """Make ``event.set()`` safe to call while another thread adds or removes waiters.

    Call it on the event loop's thread (or before the event has waiters): the waiters are
    moved to a :class:`SnapshotDeque`. Returns False when the event does not have the
    private ``_waiters`` deque this relies on (another Python version), leaving it as it is.
    """
    waiters = getattr(event, "_waiters", None)
    if isinstance(waiters, SnapshotDeque):
        return True
    if not isinstance(waiters, collections.deque):
        return False
    event._waiters = SnapshotDeque(waiters)  # type: ignore[attr-defined]
    return True


def guard_message_events(server: viser.ViserServer) -> bool:
    """Guard the broadcast buffer's event now and each tab's buffer as it connects.

    Call before any tab connects. Returns False (and logs once) when viser's internals are not
    the ones this guards; the app works as before then.
    """
    try:
        ws = server._websock_server  # noqa: SLF001 - see the module docstring
        ok = guard_event(ws.get_message_buffer().message_event)
    except AttributeError:
        ok = False
    if not ok:
        _log.warning("viser's message buffers are not the ones app._viser_guard knows; not guarded")
        return False

    async def on_connect(client: viser.ClientHandle) -> None:  # runs on viser's event loop
        try:
            guard_event(client._websock_connection.get_message_buffer().message_event)  # noqa: SLF001
        except AttributeError:
            pass

    server.on_client_connect(on_connect)
    return True

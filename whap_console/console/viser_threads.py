"""Handle writes from the console's threads without racing viser's event loop (a workaround for viser 1.1).

viser's ``AsyncMessageBuffer.push`` (the path of every handle write, e.g. ``markdown.content = ...``) calls
``message_event.set()`` on an :class:`asyncio.Event` *in the writing thread*. ``asyncio.Event.set`` walks the
event's waiter deque; when the event-loop thread adds or removes a waiter at the same moment, the writer gets
``RuntimeError: deque mutated during iteration`` (seen in CI: the console's UI thread lost a panel update). The
message itself was already buffered, but the writer's code after the assignment is skipped — in a viser
callback that can be the command it was about to post.

:func:`guard_buffer` makes one buffer's event safe: a write from a foreign thread only marks the event set (what
viser reads right after) and asks the loop to wake its waiters (:class:`LoopSafeEvent`); in the loop thread it is
the stock ``set``. The event object is kept (its class is swapped) so a consumer already waiting on it is woken.
The console guards the broadcast buffer at start and each client's buffer first thing in its connect handler.
"""

from __future__ import annotations

import asyncio
import contextlib


class LoopSafeEvent(asyncio.Event):
    """An :class:`asyncio.Event` whose :meth:`set` may be called from any thread (see the module docstring).

    ``_whap_loop`` is the event loop whose thread owns the waiters."""

    _whap_loop: asyncio.AbstractEventLoop | None = None

    def set(self) -> None:
        loop = self._whap_loop
        try:
            running = asyncio.get_running_loop()
        except RuntimeError:
            running = None
        if loop is None or running is loop:
            asyncio.Event.set(self)
            return
        self._value = True  # visible at once to the writer's own thread, as the stock set makes it
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is left to wake
            loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        """In the loop thread: wake the waiters of a set the foreign thread could only mark."""
        if self._value:
            self._value = False
            asyncio.Event.set(self)


def guard_buffer(buffer) -> bool:
    """Make ``buffer.message_event`` a :class:`LoopSafeEvent` bound to ``buffer.event_loop`` (idempotent). False when
    the buffer does not have the shape this workaround knows (another viser version): nothing is changed."""
    event = getattr(buffer, "message_event", None)
    loop = getattr(buffer, "event_loop", None)
    if type(event) not in (asyncio.Event, LoopSafeEvent) or loop is None:
        return False
    event.__class__ = LoopSafeEvent
    event._whap_loop = loop
    return True


def guard_server(server) -> bool:
    """Guard a ``viser.ViserServer``'s broadcast buffer (every client's shared scene/GUI state)."""
    inner = getattr(server, "_websock_server", None)
    return inner is not None and guard_buffer(getattr(inner, "_broadcast_buffer", None))


def guard_client(client) -> bool:
    """Guard one ``viser.ClientHandle``'s own buffer (its per-client GUI, camera, notifications)."""
    conn = getattr(client, "_websock_connection", None)
    getter = getattr(conn, "get_message_buffer", None)
    return getter is not None and guard_buffer(getter())

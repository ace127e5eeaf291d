"""viser_threads: a handle write from a foreign thread never walks the event loop's waiter deque (the CI race
``panel update: deque mutated during iteration``), and still wakes the loop so the message is delivered."""

from __future__ import annotations

import asyncio
import collections
import threading

import msgspec
import viser
import zstandard
from support import wait_for
from websockets.sync.client import connect

from whap_console.console.viser_threads import LoopSafeEvent, guard_buffer, guard_client, guard_server


class _OwnedDeque(collections.deque):
    """A waiter deque that records every walk over it from a thread other than its owner (the loop's)."""

    def __init__(self, owner: int):
        super().__init__()
        self.owner, self.foreign_walks = owner, 0

    def __iter__(self):
        if threading.get_ident() != self.owner:
            self.foreign_walks += 1
        return super().__iter__()


def _loop_thread():
    loop = asyncio.new_event_loop()
    t = threading.Thread(target=loop.run_forever, daemon=True)
    t.start()
    return loop, t


def _waiting_event(loop, cls):
    """An event of class ``cls`` with one task of ``loop`` waiting on it, and that task's future."""
    async def make():
        ev = cls()
        ev._waiters = _OwnedDeque(threading.get_ident())
        return ev

    ev = asyncio.run_coroutine_threadsafe(make(), loop).result(10)
    if cls is LoopSafeEvent:
        ev._whap_loop = loop
    waiter = asyncio.run_coroutine_threadsafe(ev.wait(), loop)
    wait_for(lambda: len(ev._waiters) == 1, 10, "the loop's task to wait on the event")
    return ev, waiter


def test_stock_event_walks_waiters_in_the_writer_thread_and_the_guarded_one_does_not():
    loop, t = _loop_thread()
    try:
        stock, stock_waiter = _waiting_event(loop, asyncio.Event)
        stock.set()  # what viser's push does in the console's UI thread: the walk the loop can mutate under it
        assert stock._waiters.foreign_walks == 1
        loop.call_soon_threadsafe(lambda: None)  # viser's follow-up wake: the stock set cannot wake the loop itself
        assert stock_waiter.result(10) is True

        safe, safe_waiter = _waiting_event(loop, LoopSafeEvent)
        safe.set()
        assert safe.is_set()  # at once, in the writer's thread (viser reads it right after the push)
        assert safe_waiter.result(10) is True  # the loop woke its waiter
        assert safe._waiters.foreign_walks == 0
        # a set inside the loop thread is the stock one
        safe2, waiter2 = _waiting_event(loop, LoopSafeEvent)
        loop.call_soon_threadsafe(safe2.set)
        assert waiter2.result(10) is True and safe2._waiters.foreign_walks == 0
    finally:
        loop.call_soon_threadsafe(loop.stop)
        t.join(10)
        loop.close()
    # a closed loop: the set is marked, nothing raises
    safe.clear()
    safe.set()
    assert safe.is_set()


def test_guard_buffer_is_idempotent_and_refuses_unknown_shapes():
    class Buf:
        def __init__(self):
            self.message_event, self.event_loop = asyncio.Event(), asyncio.new_event_loop()

    b = Buf()
    try:
        ev = b.message_event
        assert guard_buffer(b) and guard_buffer(b)
        assert b.message_event is ev and type(ev) is LoopSafeEvent and ev._whap_loop is b.event_loop
        b.message_event = threading.Event()  # not an asyncio event: left alone
        assert not guard_buffer(b) and type(b.message_event) is threading.Event
        assert not guard_buffer(object())
        assert not guard_server(object()) and not guard_client(object())
    finally:
        b.event_loop.close()


def test_writes_from_two_threads_reach_a_connected_client():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        assert guard_server(server)
        guarded = []
        server.on_client_connect(lambda client: guarded.append(guard_client(client)))
        ws = connect(f"ws://127.0.0.1:{server.get_port()}", subprotocols=[f"viser-v{viser.__version__}"],
                     open_timeout=10, max_size=None)
        ws.send(msgspec.msgpack.encode({
            "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [2.0, -2.0, 1.5], "fov": 1.3,
            "near": 0.01, "far": 100.0, "image_height": 800, "image_width": 1280, "look_at": [0.0, 0.0, 0.0],
            "up_direction": [0.0, 0.0, 1.0]}))
        wait_for(lambda: guarded == [True], 30, "the client to connect and be guarded")
        md = server.gui.add_markdown("start")
        seen: list[str] = []
        dctx = zstandard.ZstdDecompressor()
        stop = threading.Event()

        def recv():
            while not stop.is_set():
                try:
                    raw = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except Exception:
                    return
                if isinstance(raw, bytes):
                    n_inner, n_comp = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                    for m in msgspec.msgpack.decode(dctx.decompress(raw[16:16 + n_comp],
                                                                   max_output_size=n_inner))["messages"]:
                        # viser sends a markdown's text as "_markdown" (in the create and in updates)
                        content = ({**(m.get("props") or {}), **(m.get("updates") or {})}.get("_markdown")
                                   if isinstance(m, dict) else None)
                        if isinstance(content, str):
                            seen.append(content)

        reader = threading.Thread(target=recv, daemon=True)
        reader.start()
        errors: list[BaseException] = []

        def write(tag: str):
            try:
                for i in range(1500):
                    md.content = f"{tag} {i}"
            except BaseException as exc:  # the race this module removes
                errors.append(exc)

        writers = [threading.Thread(target=write, args=(tag,)) for tag in ("a", "b")]
        for w in writers:
            w.start()
        for w in writers:
            w.join(60)
        assert not errors, errors
        md.content = "final"
        wait_for(lambda: "final" in seen, 30, "the last write to reach the client")
        stop.set()
        ws.close()
        reader.join(5)
    finally:
        server.stop()

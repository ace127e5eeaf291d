"""Issue 13 items 3 and 6 (token attempts): who may open the console's GUI socket, who may drive, where the GUI
may write and read recordings.

* A page on a foreign Origin (``http://evil.example``) opening viser's websocket is disconnected at connect: it
  never becomes an arbiter client, never drives.
* A per-launch token (Jupyter's way): ``/open?token=…`` on the input server sets an HttpOnly SameSite=Strict
  cookie and redirects to the console; a browser whose viser handshake carries it drives, any other views.
* Token guesses are rate limited (the attack reached ~150 guesses/s).
* Recording names from the GUI stay inside the recordings folder, and replay gives the same answer for a
  missing file and for one outside the folder (no existence oracle).
"""

from __future__ import annotations

import contextlib
import json
import time
import urllib.error
import urllib.request

import msgspec
import pytest
import viser
from support import CHROMIUM_ARGS, chromium_path, wait_for
from test_console_server import ViserWire
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from whap_console.console.app import COOKIE_NAME, Console, RecordingPathError

GUESSES = 150  # within the frame budget's burst: every guess reaches the arbiter

CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [2.0, -2.0, 1.5], "fov": 1.3,
          "near": 0.01, "far": 100.0, "image_height": 800, "image_width": 1280, "look_at": [0.3, 0.0, 0.8],
          "up_direction": [0.0, 0.0, 1.0]}


def raw_viser(c: Console, **kw):
    ws = connect(c.url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], open_timeout=10,
                 max_size=None, **kw)
    ws.send(msgspec.msgpack.encode(CAMERA))
    return ws


def closed_within(ws, timeout: float) -> int | None:
    """The close code if the server closes ``ws`` within ``timeout`` s (reading everything it sends)."""
    t_end = time.monotonic() + timeout
    try:
        while time.monotonic() < t_end:
            with contextlib.suppress(TimeoutError):
                ws.recv(timeout=0.2)
    except ConnectionClosed as e:
        return e.rcvd.code if e.rcvd is not None else -1
    return None


@pytest.mark.slow  # a console and raw sockets: over 1 s, the full run keeps it
def test_foreign_origin_cannot_open_the_gui_socket():
    c = Console(port=0).start()  # no token: the first browser would drive
    try:
        evil = raw_viser(c, origin="http://evil.example")
        assert closed_within(evil, 10) == 1008
        assert c.origins_refused == 1
        assert c.arbiter.driver is None and c.arbiter.clients() == []
        own = ViserWire(c.url)  # no Origin (not a browser): may connect; the first one drives without a token
        wait_for(lambda: c.arbiter.driver == f"viser-{1}", 10, "the console's own client to drive")
        page = raw_viser(c, origin=c.url)  # a browser on the console's own origin
        assert closed_within(page, 1.0) is None
        page.close()
        own.close()
    finally:
        c.stop()


def test_launch_token_cookie_drives_others_only_view():
    token = "launch-Token_123"
    c = Console(port=0, token=token).start()
    try:
        base = f"http://127.0.0.1:{c.input_server.port}"
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"{base}/open?token=wrong", timeout=10)
        assert e.value.code == 403

        class NoRedirect(urllib.request.HTTPRedirectHandler):
            def redirect_request(self, *a, **k):
                return None

        opener = urllib.request.build_opener(NoRedirect)
        with pytest.raises(urllib.error.HTTPError) as e:
            opener.open(c.open_url(), timeout=10)
        assert e.value.code == 303
        assert e.value.headers["Location"] == c.url
        cookie = e.value.headers["Set-Cookie"]
        assert cookie.startswith(f"{COOKIE_NAME}={token}") and "HttpOnly" in cookie and "SameSite=Strict" in cookie

        viewer = ViserWire(c.url)  # no cookie: views
        wait_for(lambda: "viser-0" in c.arbiter.clients(), 10, "the viewer")
        assert c.arbiter.driver is None
        viewer.click(viewer.find_gui("Take control", "GuiButtonMessage"))  # without the token: refused
        time.sleep(0.3)
        assert c.arbiter.driver is None
        holder = raw_viser(c, origin=c.url, additional_headers={"Cookie": f"other=1; {COOKIE_NAME}={token}"})
        wait_for(lambda: c.arbiter.driver == "viser-1", 10, "the browser holding the launch cookie to drive")
        holder.close()
        viewer.close()
    finally:
        c.stop()


def test_token_guesses_are_rate_limited():
    c = Console(port=0, token="the-real-token").start()
    try:
        hostport = f"127.0.0.1:{c.input_server.port}"
        # max_queue=None: the client keeps reading the replies (else the server's handler waits on its sends)
        with connect(f"ws://{hostport}/ws", origin=f"http://{hostport}", open_timeout=10, max_queue=None) as ws:
            ws.recv(timeout=10)  # config
            t0 = time.monotonic()
            for i in range(GUESSES):
                ws.send(json.dumps({"type": "take_control", "token": f"guess-{i}"}))
            # every guess is compared, refused unread by the arbiter's limit, or dropped by the frame limit
            wait_for(lambda: sum(c.arbiter.counters.get(k, 0) for k in
                                 ("take_control_denied_token", "take_control_rate_limited"))
                     + c.input_server.stats()["dropped_by_rate_limit"] >= GUESSES, 20, "every guess answered")
            elapsed = time.monotonic() - t0
        compared = c.arbiter.counters.get("take_control_denied_token", 0)
        print(f"\n{GUESSES} token guesses in {elapsed:.2f} s: {compared} compared, "
              f"{c.arbiter.counters.get('take_control_rate_limited', 0)} refused unread")
        assert compared <= 5 + 2.0 * elapsed + 1  # burst 5, then 2 per second per client
        # the launch link's guesses too
        refused = 0
        for i in range(20):
            try:
                urllib.request.urlopen(f"http://{hostport}/open?token=guess{i}", timeout=10)
            except urllib.error.HTTPError as e:
                refused += e.code == 403
        assert refused == 20
        assert c.input_server.stats()["refused_handshakes"].get("token_rate_limited", 0) >= 10
        assert c.arbiter.driver is None
    finally:
        c.stop()


def notifications(w: ViserWire) -> list[tuple[str, str]]:
    with w._lock:
        return [(m["props"]["title"], m["props"]["body"]) for m in w.messages
                if m.get("type") == "NotificationShowMessage"]


def test_gui_recordings_stay_in_the_recordings_folder(tmp_path):
    recs = tmp_path / "recs"
    outside = tmp_path / "outside.whaprec"
    outside.write_bytes(b"not yours")
    c = Console(port=0, recordings_dir=recs).start()
    try:
        # the rules, directly
        for bad in ("../outside.whaprec", str(outside), "sub/x.whaprec", ".hidden", "..", "a\x00b"):
            with pytest.raises(RecordingPathError):
                c.recording_path(bad, for_writing=True)
        recs.mkdir(exist_ok=True)
        (recs / "link.whaprec").symlink_to(outside)
        answers = set()
        for name in ("../outside", str(outside), "link.whaprec", "missing.whaprec"):
            with pytest.raises(RecordingPathError) as e:
                c.recording_path(name)
            answers.add(str(e.value).replace(repr(name if name.endswith(".whaprec") else name + ".whaprec"), "N"))
        assert answers == {"no recording named N in the recordings folder"}, answers  # one answer for all

        # through the GUI, as the attack did
        w = ViserWire(c.url)
        wait_for(lambda: c.arbiter.driver == "viser-0", 10, "driver")
        text = w.find_gui("Recording file", "GuiTextMessage")
        record = w.find_gui("Record", "GuiButtonMessage")
        for bad in (str(tmp_path / "evil.whaprec"), "../evil.whaprec"):
            n = len(notifications(w))
            w.set_value(text, bad)
            wait_for(lambda bad=bad: c.panels[0].replay_path.value == bad, 5, "the file name")
            w.click(record)
            wait_for(lambda n=n: len(notifications(w)) > n, 10, "the refusal")
            assert notifications(w)[-1][0] == "Cannot record"
            assert c.recorder is None
        assert not (tmp_path / "evil.whaprec").exists()
        assert outside.read_bytes() == b"not yours"
        replies = []
        for name in (str(outside), "missing.whaprec"):
            n = len(notifications(w))
            w.set_value(text, name)
            wait_for(lambda name=name: c.panels[0].replay_path.value == name, 5, "the file name")
            w.click(w.find_gui("Open for replay", "GuiButtonMessage"))
            wait_for(lambda n=n: len(notifications(w)) > n, 10, "the answer")
            replies.append(notifications(w)[-1])
        assert replies[0][0] == replies[1][0] == "Cannot open recording"
        assert replies[0][1].replace(repr(str(outside)), "N") == replies[1][1].replace("'missing.whaprec'", "N")
        assert c.replay is None
        # a plain name records inside the folder
        w.set_value(text, "mine")
        wait_for(lambda: c.panels[0].replay_path.value == "mine", 5, "the file name")
        w.click(record)
        wait_for(lambda: c.recorder is not None, 10, "recording")
        w.click(record)
        wait_for(lambda: c.recorder is None and (recs / "mine.whaprec").exists(), 10, "the saved file")
        w.close()
    finally:
        c.stop()


@pytest.mark.slow
@pytest.mark.browser
def test_browser_opens_the_launch_link_and_drives():
    """The printed link in a real Chromium: the cookie set on the input server's port reaches viser's socket."""
    chromium = chromium_path()
    from playwright.sync_api import sync_playwright

    c = Console(port=0, token="per-launch-abc").start()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, headless=True, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page()
                page.goto(c.open_url())
                assert page.url.rstrip("/") == c.url
                wait_for(lambda: c.arbiter.driver == "viser-0", 60, "the browser with the launch cookie to drive")
                other = browser.new_context().new_page()  # a fresh profile: no cookie
                other.goto(c.url)
                wait_for(lambda: 1 in c.panels and 0 in c.panels, 60, "the second browser's panel")
                assert c.arbiter.driver == "viser-0"
                assert c.panels[1].cookie_token is None and c.panels[0].cookie_token == "per-launch-abc"
            finally:
                browser.close()
    finally:
        c.stop()

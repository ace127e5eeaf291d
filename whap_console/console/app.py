"""The browser console: control loop + viser server + input server, and ``run_console`` for the CLI.

Threads (all stopped and joined by :meth:`Console.stop`):

* ``whap-control-loop`` (:class:`~whap_console.sim.loop.ControlLoop`) — owns the simulation, steps it at the
  control rate (100 Hz default). Its snapshot subscriber here is cheap: it copies the plotted signals into ring
  buffers (:class:`~.plots.PlotHistory`), keeps the scene events and feeds the recorder (the loop itself applies
  the arbiter's twist frame: one owner).
* ``whap-console-ui`` — the UI thread: at ``scene_hz`` (40 Hz) it reads ``loop.latest()`` and updates the 3-D
  scene inside ``server.atomic()`` (link poses from pinocchio, 49 sensor colours; ~0.25 ms), applies scene
  events (obstacles), and at ``plot_hz`` (10 Hz) refreshes the plots and the status text of every browser.
  Keeping the viser work off the loop thread keeps the control period free of websocket jitter.
* viser's server thread (+ its callback thread pool) and the input server's thread
  (:class:`~whap_console.console.input.InputServer`, the gamepad/keyboard page).

GUI callbacks are ``async`` (viser awaits them on its websocket event loop, not in its shared thread pool) and
cheap: they only post commands to the loop (or to the thread-safe input arbiter) and ask the UI thread to
re-sync; file work (record / replay) runs on the ``whap-console-jobs`` thread.

Under attack (issue 13):

* **STOP** runs first on viser's event loop, unconditionally: the arbiter's stop at once, then a priority
  command the loop applies ahead of its queue (:meth:`ControlLoop.post_priority`); the loop logs the receipt
  and application times (``loop.stop_log``, server clock).
* **GUI floods**: every other GUI message passes a per-browser budget (:attr:`Console.gui_limiter`, 100/s,
  bursts of 200; beyond it a value update is applied later by the UI thread with the element's latest value,
  a click is dropped) and a viewer's driving message is refused before any work; refusals notify at most once
  a second. Nothing a browser sends lands in viser's thread pool. A client sending more than
  ``GUI_KICK_PER_S`` GUI, camera or gizmo messages within one second (no person does; a slider drag is ~60/s)
  is disconnected: viser decodes every message before any callback sees it, so a flood can only be bounded by
  closing its connection. Panels are built at most ``PANEL_BUILDS`` per second (a reconnect flood).
* **Origin**: a browser page whose ``Origin`` is not this console's own is disconnected at connect (a
  non-browser client without an Origin may view; it could forge any header anyway, so driving needs the token).
* **Token** (``run_console`` makes a per-launch one unless ``--no-token``): printed as a link to the input
  server's ``/open?token=…``, which sets an HttpOnly SameSite=Strict cookie and redirects to the console; a
  browser whose viser handshake carries that cookie may drive (the first one takes control at connect), any
  other may view, or drive after typing the token. Token attempts are rate limited.
* **Recordings** named in the GUI are file names inside one folder (``recordings_dir``); a name that is not
  a plain file name, leaves the folder (symlinks included) or does not exist gets the same answer.
* **Takeover**: the loop switches Enable motion off in the cycle that sees a new driver.
* **Liveness**: the sliders count only while the driver's embedded input page beats (>= 20 Hz; 0.2 s).

What this relies on in viser 1.1 (tested in ``tests/test_attack_*.py``): async GUI callbacks are awaited on
the event loop; ``server._websock_server._live_connections[client_id]`` is the client's websockets
``ServerConnection`` (its ``request.headers`` give Origin and Cookie) and ``server._event_loop`` its loop.

Who drives: one :class:`~whap_console.console.input.InputArbiter` decides. Each browser is an arbiter client
(``viser-<id>``, its embedded input page shares the identity through a link key). Without ``--token`` the first
browser to connect drives; with a token nobody drives until someone presses *Take control* with it. Others are
viewers; a driver's disconnect zeroes the twist (the arbiter reports "no driver").
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import queue
import secrets
import signal
import sys
import threading
import time
from dataclasses import replace
from http.cookies import CookieError, SimpleCookie
from pathlib import Path

import numpy as np

from whap_console.console import camera as camera_mod
from whap_console.console.ghost import FilterView
from whap_console.console.input import InputArbiter, InputServer, SpaceMouseSource, input_status_line
from whap_console.console.input.input_server import CONSOLE_LIMITS
from whap_console.console.input.limits import KeyedLimiter
from whap_console.console.panel import ClientPanel, clearance_status_lines
from whap_console.console.plots import PlotHistory
from whap_console.console.scene import SceneView
from whap_console.core import faults as faults_core
from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import Obstacle
from whap_console.core.rotations import rotation_from_wxyz, validated_pose
from whap_console.io import recording as recording_io
from whap_console.io import scenario as scenario_io
from whap_console.sim.loop import Call, ControlLoop, SetEnabled, UpdateObstacle
from whap_console.sim.simulation import Simulation

COOKIE_NAME = "whap_token"
SLIDER_TIMEOUT_S = 0.2  #: [s] the driver's page heartbeat may be silent this long before the sliders stop
GUI_RATE = (100.0, 200.0)  #: GUI messages per second per browser, burst (a slider drag sends ~60/s)
GUI_KICK_PER_S = 400  #: a browser sending more GUI/camera/gizmo messages than this within one second is cut off
PANEL_BUILDS = (2.0, 6.0)  #: panels built per second (all browsers together), burst


class RecordingPathError(ValueError):
    """A recording name from the GUI that is not a plain name inside the recordings folder."""


_WILDCARD = ("", "0.0.0.0", "::", "[::]")


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def lan_address() -> str:
    """This machine's address on its default route (no packet is sent), for pages served on a wildcard bind;
    127.0.0.1 when there is none."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.connect(("10.255.255.255", 1))
        return sock.getsockname()[0]
    except OSError:
        return "127.0.0.1"
    finally:
        sock.close()


class Console:
    """The whole console, startable and stoppable from tests without blocking.

    Args:
        host, port: viser bind address (default loopback; ``port=0`` = any free port, see :attr:`port`).
        input_port: port of the gamepad/keyboard input page (0 = free).
        token: secret needed to take control (recommended when binding beyond loopback).
        scenario: scenario TOML file (:mod:`whap_console.io.scenario`), else the built-in PUMA + pipe scene.
        record: record the session to this file (:mod:`whap_console.io.recording`, when available).
        rate: control rate [Hz] (default: the scenario's, else 100 Hz).
        sim: an already built :class:`Simulation` (tests); overrides ``scenario``.
        scene_hz, plot_hz: UI refresh rates [Hz].
        recordings_dir: the one folder GUI recordings are written to and replayed from (default
            ``./recordings``, created when first recording).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, input_port: int = 0, token: str | None = None,
                 scenario: str | Path | None = None, record: str | Path | None = None, rate: float | None = None,
                 sim: Simulation | None = None, scene_hz: float = 40.0, plot_hz: float = 10.0,
                 verbose: bool = False, recordings_dir: str | Path = "recordings"):
        self.host = host
        self.requested_port = int(port)
        self.input_port = int(input_port)
        self.token = token or None
        self.scenario_path = Path(scenario) if scenario else None
        self.record_path = Path(record) if record else None
        self.recordings_dir = Path(recordings_dir)
        self.rate = rate
        self.scene_hz = float(scene_hz)
        self.plot_hz = float(plot_hz)
        self.verbose = verbose
        self.scenario_module = scenario_io
        self.faults_module = faults_core
        self.recording_module = recording_io
        self.start_q = None
        self.sim = sim if sim is not None else self._build_sim()
        self.calibration = self.sim.calibration
        self.v_far = float(self.sim.physics.v_far)
        self.injector = self.monitor = None
        if self.sim.fault_monitor is None:
            self.injector, self.monitor = self.faults_module.install_faults(self.sim)
        elif self.sim.fault_monitor is not None:
            self.injector, self.monitor = self.sim.fault_injector, self.sim.fault_monitor
        self.arbiter = InputArbiter(token=self.token, auto_driver=self.token is None,
                                    slider_timeout_s=SLIDER_TIMEOUT_S)
        self.arbiter.on_takeover_request = self.on_takeover_request  # issue 17: the driver's tab is told
        self.arbiter.on_takeover_resolved = self.on_takeover_resolved
        self.gui_limiter = KeyedLimiter(*GUI_RATE)
        self.panel_builds = KeyedLimiter(*PANEL_BUILDS)
        self._flood_window: dict[int, list] = {}  # client id -> [window start [s], messages]
        self.kicked = 0
        self.messages_counted = 0  #: GUI/camera/gizmo messages received from all clients
        self.gui_edits: dict[str, float] = {}  #: GUI element uuid -> time [s] of the driver's last edit
        self.origins_refused = 0
        self._sync_requested = threading.Event()
        self._jobs: queue.Queue = queue.Queue(maxsize=8)
        self._jobs_thread: threading.Thread | None = None
        self.arbiter.set_frame(self.sim.config.twist_frame)  # from now on the arbiter owns the frame
        self.initial_strategy = self.sim.config.strategy  # read before the loop owns the simulation
        self.loop = ControlLoop(self.sim, rate_hz=1.0 / self.sim.config.dt, input_source=self.arbiter)
        self.history = PlotHistory(self.sim.robot.n, self.sim.skin.count)
        self.obstacles: list[Obstacle] = [o.copy() for o in self.sim.obstacles]
        self.initial_obstacles: list[Obstacle] = [o.copy() for o in self.sim.obstacles]  # for Reset scene
        self.server = None
        self.input_server = None
        self.spacemouse = None
        self.scene: SceneView | None = None
        self.panels: dict[int, ClientPanel] = {}
        self._panels_lock = threading.RLock()
        self._events: list = []
        self._events_lock = threading.Lock()
        self._moves: dict[str, tuple] = {}
        self._moves_lock = threading.Lock()
        self._moves_posted = False
        self._ui_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._obstacle_counter = 0
        self._spawn_lock = threading.Lock()
        self._spawn_clearance = None  # the Console's own ClearanceModel, for spawn_position
        self._driver_lock = threading.Lock()
        self._last_driver = None
        self.ui_stats: dict = {"scene_hz": 0.0, "scene_update_ms": 0.0}
        self.errors: list[str] = []
        self.recorder = None
        self.replay = None
        self._started = False

    # --- construction ---------------------------------------------------------------------------------------
    def _build_sim(self) -> Simulation:
        if self.scenario_path is not None:
            sc = self.scenario_module.load_scenario(self.scenario_path)
            if self.rate:
                sc.config = replace(sc.config, dt=1.0 / float(self.rate))
            self.start_q = None if sc.start_pose is None else tuple(float(v) for v in sc.start_pose)
            self.scenario = sc
            return self.scenario_module.build_simulation(sc)
        self.scenario = None
        changes = {"dt": 1.0 / float(self.rate)} if self.rate else {}
        return Simulation.default(**changes)

    @staticmethod
    def arbiter_key(client_id: int) -> str:
        return f"viser-{client_id}"

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url_host(self) -> str:
        if self.host in _WILDCARD:
            return "127.0.0.1"
        return f"[{self.host}]" if ":" in self.host and not self.host.startswith("[") else self.host

    @property
    def url(self) -> str:
        return f"http://{self.url_host}:{self.port}"

    @property
    def public_host(self) -> str:
        """The host name browsers use for the embedded input page: the bind address, or on a wildcard bind
        this machine's LAN address (so that remote browsers reach it too)."""
        if self.host in _WILDCARD:
            if not hasattr(self, "_lan"):
                self._lan = lan_address()
            return self._lan
        return self.url_host

    def open_url(self, host: str | None = None) -> str:
        """The link to print when a token is set: the input server's ``/open?token=…`` (sets the cookie, then
        redirects to the console)."""
        from urllib.parse import quote

        return (f"http://{host or self.url_host}:{self.input_server.port}/open?token="
                f"{quote(self.token or '', safe='')}")

    def input_iframe_html(self, link: str) -> str:
        """The ``<iframe>`` of the gamepad/keyboard page, acting as the browser's arbiter identity (link key;
        the token is never put in the URL: the page asks for it when taking control)."""
        if self.input_server is None:
            return "<small>input page unavailable</small>"
        return self.input_server.iframe_html(link=link, host=self.public_host, height_px=330)

    # --- lifecycle ------------------------------------------------------------------------------------------
    def start(self) -> Console:
        if self._started:
            return self
        import viser

        self._stop.clear()
        try:
            self.server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=self.verbose)
            port = self.server.get_port()
            origins = {f"http://127.0.0.1:{port}", f"http://localhost:{port}"}
            origins.add(f"http://{self.public_host}:{port}")
            self.allowed_origins = {o.lower() for o in origins} | {f"http://[::1]:{port}"}
            self.input_server = InputServer(self.arbiter, host=self.host, port=self.input_port,
                                            allowed_origins=sorted(origins), open_redirect=self.url,
                                            cookie_name=COOKIE_NAME, **CONSOLE_LIMITS).start()
            self.spacemouse = SpaceMouseSource(self.arbiter)
            if not self.spacemouse.start():  # no pyspacemouse / no device: the source stays silent
                self.spacemouse = None
            self._build_scene()
            self.loop.subscribe(self._on_snapshot)
            if self.record_path is not None:
                self.start_recording(self.record_path)
            import viser._messages as viser_messages

            for cls in (viser_messages.GuiUpdateMessage, viser_messages.ViewerCameraMessage,
                        viser_messages.TransformControlsUpdateMessage, viser_messages.GuiButtonHoldMessage):
                self.server._websock_server.register_handler(cls, self._count_message)
            self.server.on_client_connect(self._on_connect)
            self.server.on_client_disconnect(self._on_disconnect)
            self._ui_thread = threading.Thread(target=self._ui_run, name="whap-console-ui", daemon=True)
            self._ui_thread.start()
            self._jobs_thread = threading.Thread(target=self._jobs_run, name="whap-console-jobs", daemon=True)
            self._jobs_thread.start()
            self.loop.start()
        except BaseException:
            self.stop()
            raise
        self._started = True
        return self

    def _build_scene(self) -> None:
        s = self.server
        s.gui.configure_theme(dark_mode=False, show_share_button=False, brand_color=(40, 90, 160),
                              control_width="medium")
        with contextlib.suppress(Exception):
            s.gui.set_panel_label("whap-console")
        position, look_at = self.initial_camera()
        s.initial_camera.position = tuple(float(v) for v in position)
        s.initial_camera.look_at = tuple(float(v) for v in look_at)
        try:  # controls docked left, plots docked right (ClientPanel), the 3-D view in between
            s.gui.main_panel.dock_left()
            s.gui.main_panel.set_width(330)
        except Exception:
            pass
        self.scene = SceneView(s, self.sim.robot, self.sim.skin, self.calibration, self.v_far,
                               sim_joint_names=self.sim.robot.joint_names)
        self.scene.build()
        self.scene.on_drag = self._on_drag
        self.scene.on_pick = self._on_pick
        self.filter_view = FilterView(self.scene)
        self.filter_view.build()
        self.scene.set_obstacles(self.obstacles)
        self.scene.update(self.sim.q, None)

    def initial_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """``(position, look_at)`` [m]: the scenario's ``[camera]``; else, for a scenario, a camera that fits the
        arm and every obstacle (:func:`~whap_console.console.camera.fit_camera`); else the built-in scene's view
        from the side the forearm's sensed inner face and the default pipe are seen from."""
        sc = getattr(self, "scenario", None)
        if sc is not None and getattr(sc, "camera", None) is not None:
            return np.asarray(sc.camera[0], float), np.asarray(sc.camera[1], float)
        if sc is not None:
            return camera_mod.fit_camera(self.sim.robot, self.sim.q, self.sim.obstacles)
        return camera_mod.DEFAULT_POSITION.copy(), camera_mod.DEFAULT_LOOK_AT.copy()

    def stop(self) -> None:
        """Stop everything (idempotent): UI thread, control loop, recorder, input server, viser server."""
        self._stop.set()
        if self._ui_thread is not None:
            self._ui_thread.join(3.0)
            self._ui_thread = None
        if self._jobs_thread is not None:
            self._jobs.put(None)
            self._jobs_thread.join(3.0)
            self._jobs_thread = None
        self.loop.stop()
        saved = self.stop_recording()
        self.saved_recording = saved if saved is not None else getattr(self, "saved_recording", None)
        if self.spacemouse is not None:
            self.spacemouse.stop()
            self.spacemouse = None
        if self.input_server is not None:
            self.input_server.stop()
            self.input_server = None
        if self.server is not None:
            self.server.stop()
        self._started = False

    def __enter__(self) -> Console:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- clients --------------------------------------------------------------------------------------------
    def _handshake_headers(self, client_id: int):
        """The websockets handshake headers of a viser client (viser keeps the connection in
        ``_websock_server._live_connections``); None if it is gone."""
        conn = getattr(self.server._websock_server, "_live_connections", {}).get(client_id)
        return None if conn is None else conn.request.headers

    def origin_allowed(self, origin: str | None) -> bool:
        """A browser page may open the GUI socket only from this console's own origin; a client sending no
        Origin (not a browser) is let in to view."""
        return origin is None or origin.strip().rstrip("/").lower() in self.allowed_origins

    def _disconnect_client(self, client_id: int, reason: str, abort: bool = False) -> None:
        """Close a viser client's websocket (code 1008), or with ``abort`` drop its TCP connection at once
        (what it already sent is discarded unread: the only way to stop paying for a flood)."""
        conn = getattr(self.server._websock_server, "_live_connections", {}).get(client_id)
        if conn is None:
            return
        if abort:
            self.server._event_loop.call_soon_threadsafe(conn.transport.abort)
        else:
            asyncio.run_coroutine_threadsafe(conn.close(1008, reason), self.server._event_loop)

    def _count_message(self, client_id: int, message) -> None:
        """viser's event loop, for every GUI/camera/gizmo message of every client (before any callback): cut
        off a client that floods (see the module docstring)."""
        now = time.monotonic()
        self.messages_counted += 1
        uuid = getattr(message, "uuid", None)
        if uuid is not None and type(message).__name__ == "GuiUpdateMessage" \
                and self.arbiter.is_driver(self.arbiter_key(client_id)):
            # the driver's edit, marked before viser applies it: the UI thread's mirror leaves it alone
            if len(self.gui_edits) > 4096:
                self.gui_edits.clear()
            self.gui_edits[uuid] = now
        w = self._flood_window.get(client_id)
        if w is None or now - w[0] > 1.0:
            if w is None and len(self._flood_window) > 1024:
                self._flood_window.clear()
            w = self._flood_window[client_id] = [now, 0]
        w[1] += 1
        if w[1] == GUI_KICK_PER_S + 1:
            self.kicked += 1
            self._disconnect_client(client_id, "too many messages", abort=True)

    def _cookie_token(self, headers) -> str | None:
        """The launch token carried by the handshake's cookie, if it is the right one."""
        if headers is None or not self.arbiter.token_required:
            return None
        for raw in headers.get_all("Cookie"):
            try:
                jar = SimpleCookie(raw)
            except CookieError:
                continue
            morsel = jar.get(COOKIE_NAME)
            if morsel is not None and self.arbiter.check_token(morsel.value):
                return morsel.value
        return None

    def _on_connect(self, client) -> None:
        if self._stop.is_set():
            return
        headers = self._handshake_headers(client.client_id)
        origins = headers.get_all("Origin") if headers is not None else []
        if len(origins) > 1 or not self.origin_allowed(origins[0] if origins else None):
            self.origins_refused += 1
            self._disconnect_client(client.client_id, "origin not allowed")
            return
        if not self.panel_builds.allow("all"):
            self._disconnect_client(client.client_id, "too many connections, try again")  # browsers retry
            return
        with contextlib.suppress(Exception):
            client.camera.up_direction = (0.0, 0.0, 1.0)
        cookie_token = self._cookie_token(headers)
        panel = ClientPanel(self, client, cookie_token=cookie_token)  # lists itself in self.panels
        if cookie_token is not None and self.arbiter.driver is None:
            self.arbiter.take_control(panel.key, cookie_token)  # the browser that opened the printed link drives
        self.sync_panels()

    def _on_disconnect(self, client) -> None:
        self._flood_window.pop(client.client_id, None)
        with self._panels_lock:
            panel = self.panels.pop(client.client_id, None)
        if panel is not None:
            panel.close()  # the arbiter zeroes the twist if it was the driver
        else:
            self.arbiter.disconnect(self.arbiter_key(client.client_id))
        if not self._stop.is_set():
            self.sync_panels()

    def _panel_list(self) -> list[ClientPanel]:
        with self._panels_lock:
            return [p for p in self.panels.values() if p.ready and not p.removed]

    def request_sync(self) -> None:
        """Ask the UI thread to mirror the state into every panel soon (GUI callbacks never sync inline)."""
        self._sync_requested.set()

    def run_job(self, fn) -> bool:
        """Run ``fn()`` on the job thread (file work from GUI callbacks); False when the queue is full."""
        try:
            self._jobs.put_nowait(fn)
            return True
        except queue.Full:
            return False

    def _jobs_run(self) -> None:
        while True:
            fn = self._jobs.get()
            if fn is None or self._stop.is_set():
                return
            try:
                fn()
            except Exception as exc:
                self._error(f"job: {type(exc).__name__}: {exc}")

    def sync_panels(self) -> None:
        """Mirror the loop/arbiter state into every panel (the UI thread; a new driver's motion-off is the
        loop's own takeover rule)."""
        for p in self._panel_list():
            try:
                p.flush_pending()
                p.sync()
            except Exception as exc:  # a browser that just left
                self._error(f"panel sync: {exc}")
        self.update_gizmo()

    # --- takeover etiquette (the arbiter decides; these only tell the browsers) ------------------------------
    def notify_client(self, key: str, title: str, body: str, color: str = "blue", seconds: float = 4.0) -> bool:
        """A notification in the tab of arbiter client ``key`` (a browser's panel); False when it has none."""
        p = next((p for p in self._panel_list() if p.key == key), None)
        if p is None:
            return False
        p.notify(title, body, color, auto_close_s=seconds)
        return True

    def on_takeover_request(self, driver_id, requester_id) -> None:
        """The arbiter's callback: ``requester_id`` asked to drive; tell the driver how to answer."""
        grace = self.arbiter.takeover_grace_s
        self.notify_client(driver_id, "Another browser asks to drive",
                           f"It takes control in {grace:.0f} s. Press “Keep control” (top of the panel) to keep "
                           "driving, or “Release control” to hand over now.", "orange", grace)
        self.request_sync()

    def on_takeover_resolved(self, driver_id, requester_id, outcome: str) -> None:
        """The arbiter's callback: the takeover request ended (``outcome``, see the arbiter)."""
        if outcome in ("timeout", "released", "driver_left"):
            self.notify_client(driver_id, "Control taken", "Another browser drives now; you view.", "yellow")
            self.notify_client(requester_id, "Driving", "You drive now. Switch “Enable motion” on to move.", "green")
        elif outcome == "refused":
            self.notify_client(driver_id, "You kept control", "The other browser was refused.", "green")
            self.notify_client(requester_id, "Refused", "The driver kept control.", "red")
        self.request_sync()

    def driver_panel(self) -> ClientPanel | None:
        driver = self.arbiter.driver
        return next((p for p in self._panel_list() if p.key == driver), None)

    def update_gizmo(self) -> None:
        """The one gizmo: in the driver's browser, on the driver's selected obstacle (none while replaying or
        when nobody drives)."""
        if self.scene is None:
            return
        p = self.driver_panel() if self.replay is None else None
        try:
            if p is None:
                self.scene.set_gizmo(None, None)
            else:
                self.scene.set_gizmo(p.client, p._selected, bool(p.rotate_cb.value))
        except Exception as exc:  # the driver's browser just left
            self._error(f"gizmo: {exc}")

    def _on_pick(self, client_id: int, kind: str, name: str, index: int | None) -> None:
        """A click in the 3-D view (viser's thread pool): an obstacle selects it in that browser's panel, a
        sensor disk shows its name, reading and estimate there."""
        with self._panels_lock:
            panel = self.panels.get(client_id)
        if panel is None or not panel.ready:
            return
        if kind == "obstacle":
            panel.pick_obstacle(name)
            self.update_gizmo()
        elif kind == "sensor" and index is not None:
            panel.show_pick(self.sensor_readout(index))

    def sensor_readout(self, index: int) -> str:
        """Markdown: sensor ``index``'s name, link, reading [V] and distance estimate (Eq. 9 inverted) [mm]."""
        skin, cal = self.sim.skin, self.calibration
        snap = self.current_snapshot()
        text = f"**Sensor {skin.names[index]}** on {skin.link_names[index]}"
        if snap is None:
            return text + " — no reading yet"
        reading = float(snap.readings[index])
        est = float(snap.distance_estimate[index]) if len(snap.distance_estimate) > index else float("nan")
        valid = bool(np.asarray(getattr(snap, "valid", np.ones(skin.count, bool)))[index])
        if not valid:
            est_txt = "invalid (fault)"
        elif np.isfinite(est) and est <= cal.d_max:
            est_txt = f"{est * 1000:.0f} mm"
        else:
            est_txt = f"nothing within d_max ({cal.d_max * 1000:.0f} mm)"
        return (f"{text}: reading {reading:.3f} V (c_max {float(cal.c_max[index]):.3f}, c_min "
                f"{float(cal.c_min[index]):.3f}) · estimate {est_txt}")

    def current_frame(self) -> str:
        return self.arbiter.frame

    def current_strategy(self) -> str:
        snap = self.loop.latest()
        return snap.strategy if snap is not None else self.initial_strategy

    def may_drive(self, client_id: int | None) -> bool:
        return client_id is not None and self.arbiter.is_driver(self.arbiter_key(client_id)) and self.replay is None

    # --- obstacles ------------------------------------------------------------------------------------------
    def _on_drag(self, name: str, client_id, phase: str, wxyz: np.ndarray, position: np.ndarray) -> bool:
        """A gizmo moved (viser event loop). Accepted from the driver only; coalesced into one loop command."""
        if not self.may_drive(client_id):
            return False
        try:  # a NaN or non-unit quaternion, or a position far out, never reaches the loop
            wxyz, position = validated_pose(wxyz, position)
        except ConfigError:
            return False
        with self._moves_lock:
            self._moves[name] = (tuple(float(v) for v in position), rotation_from_wxyz(wxyz))
            post = not self._moves_posted
            self._moves_posted = True
        if post:
            self.loop.post(Call(self._apply_moves, "obstacle drag"))
        return True

    def _apply_moves(self, loop: ControlLoop) -> None:
        """Loop thread: apply the latest pose of every dragged obstacle."""
        with self._moves_lock:
            moves, self._moves = self._moves, {}
            self._moves_posted = False
        for name, (pos, rot) in moves.items():
            if any(o.name == name for o in loop.sim.obstacles):
                kind = next(o.kind for o in loop.sim.obstacles if o.name == name)
                UpdateObstacle(name, position_in_world=pos,
                               rotation_obstacle_to_world=None if kind == "sphere" else rot).apply(loop)

    def reset_scene(self) -> None:
        """Obstacles back to the scenario's (the arm stays where it is)."""
        obstacles = [o.copy() for o in self.initial_obstacles]
        self.loop.post(Call(lambda loop: loop.sim.set_obstacles([o.copy() for o in obstacles]), "reset scene"))

    def play_fig6(self, key: str, speed: float = 0.200) -> None:
        """Stage the paper's Fig. 6 experiment for the driver ``key``: home pose, the Fig. 6 pipe
        (:func:`~whap_console.sim.scenes.fig6_pipe`), the tool-frame waist-rotation twist
        (:func:`~whap_console.sim.scenes.waist_rotation_twist`) at ``speed`` [m/s] on the sliders, strategy
        ``whap`` (Eq. 14), motion on, plots reset. The arm slows inside d_max and rests near d_min."""
        from whap_console.sim import scenes

        robot = self.sim.robot
        twist = scenes.waist_rotation_twist(robot, speed)
        pipe = scenes.fig6_pipe(robot, self.sim.skin)
        arb = self.arbiter
        if not arb.is_driver(key):
            return
        op = self.loop.operator
        scale = np.array([op.v_max] * 3 + [op.w_max] * 3)
        if np.any(np.abs(twist) > scale):  # the maximum speeds cannot express it: make room
            op_v = max(op.v_max, float(np.max(np.abs(twist[:3]))))
            op_w = max(op.w_max, float(np.max(np.abs(twist[3:]))))
        else:
            op_v, op_w = op.v_max, op.w_max
        fraction = twist / np.array([op_v] * 3 + [op_w] * 3)
        arb.set_active_source("sliders", key)
        arb.set_frame("tool", key)

        def fn(loop: ControlLoop) -> None:
            sim = loop.sim
            loop.operator.enabled = False
            sim.reset(robot.home.copy())
            sim.set_obstacles([pipe])
            sim.set_strategy("whap")
            sim.set_twist_frame("tool")
            loop.operator.speed_scale = 1.0
            loop.operator.v_max, loop.operator.w_max = op_v, op_w
            loop.operator.slider_fraction = fraction.copy()
            self.history.clear()
            loop.operator.enabled = True

        self.loop.post(Call(fn, "play fig6"))
        arb.post_sliders(key, tuple(float(v) for v in fraction))
        p = self.driver_panel()
        if p is not None:
            for s_, v in zip(p.sliders, fraction, strict=False):
                s_.value = round(float(v), 2)
            p._touch(p.enable_cb)

    def new_obstacle(self, label: str, camera: tuple | None = None) -> Obstacle:
        """A new obstacle of GUI kind ``label`` (pipe, sphere, box, plate) with a unique name, in front of the
        ``camera`` ``(position, look_at)`` [m] of the browser that asked (default: the initial camera), clear of
        the arm by more than d_max and not hidden behind it (:func:`~whap_console.console.camera.spawn_position`)."""
        names = {o.name for o in self.obstacles}
        while True:
            self._obstacle_counter += 1
            name = f"{label}{self._obstacle_counter}"
            if name not in names:
                break
        cam_pos, look = camera if camera is not None else self.initial_camera()
        cam_pos, look = np.asarray(cam_pos, float), np.asarray(look, float)
        facing = cam_pos - look
        facing[2] = 0.0
        facing = facing / np.linalg.norm(facing) if np.linalg.norm(facing) > 1e-6 else np.array([-1.0, 0.0, 0.0])
        if label == "pipe":
            o = Obstacle.cylinder(name, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.03, 0.4)
        elif label == "sphere":
            o = Obstacle.sphere(name, (0.0, 0.0, 0.0), 0.06)
        elif label == "box":
            o = Obstacle.box(name, (0.0, 0.0, 0.0), (0.15, 0.15, 0.15))
        else:
            o = Obstacle.plate(name, (0.0, 0.0, 0.0), tuple(facing), 0.4, 0.4, 0.01)
        with self._spawn_lock:
            if self._spawn_clearance is None:
                from whap_console.core.clearance import ClearanceModel

                self._spawn_clearance = ClearanceModel(self.sim.robot)
            snap = self.loop.latest()
            q = snap.q if snap is not None else self.sim.q
            o.position_in_world = camera_mod.spawn_position(
                self.sim.robot, q, self._spawn_clearance, cam_pos, look, camera_mod.obstacle_radius(o),
                self.calibration.d_max, self.obstacles)
        return o

    def download_scenario(self, client) -> None:
        mod = self.scenario_module

        def fn(loop: ControlLoop) -> None:
            sc = mod.scenario_from_simulation(loop.sim, name="saved", description="saved from whap-console")
            text = mod.scenario_to_toml(sc)
            client.send_file_download("whap_scene.toml", text.encode("utf-8"))

        self.loop.post(Call(fn, "download scenario"))

    # --- faults ---------------------------------------------------------------------------------------------
    @property
    def faults_available(self) -> bool:
        return self.injector is not None and self.monitor is not None

    def post_fault_action(self, action: str, index: int, kind: str, value: float) -> None:
        inj, mon = self.injector, self.monitor
        if inj is None or mon is None:
            return

        def fn(loop: ControlLoop) -> None:
            if action == "inject":
                inj.inject(index, kind, value if kind == "offset" else None)
            elif action == "clear":
                inj.clear(index)
                mon.clear(index)
            elif action == "bypass":
                mon.bypass(index)
            elif action == "unbypass":
                mon.unbypass(index)

        self.loop.post(Call(fn, f"fault {action}"))

    # --- recording / replay -----------------------------------------------------------------------------------
    @property
    def recording(self) -> bool:
        return self.recorder is not None

    def start_recording(self, path) -> None:
        """Start recording to ``path`` (the Recorder is created in the loop thread, where the simulation lives;
        :meth:`_on_snapshot` appends every step)."""
        mod = self.recording_module
        path = Path(path)
        done = threading.Event()
        err: list = []

        def fn(loop: ControlLoop) -> None:
            try:
                self.recorder = mod.Recorder(path, loop.sim, getattr(self, "scenario", None))
            except Exception as exc:  # e.g. the folder does not exist
                err.append(exc)
            finally:
                done.set()

        if self.loop._thread is None:  # not running yet (--record at start-up): create it here
            fn(self.loop)
        else:
            self.loop.post(Call(fn, "start recording"))
            done.wait(2.0)
        if err:
            raise err[0]

    def stop_recording(self) -> Path | None:
        rec, self.recorder = self.recorder, None
        if rec is None:
            return None
        try:
            return rec.close()
        except Exception as exc:
            self._error(f"recorder: {exc}")
            return None

    def toggle_recording(self, panel) -> None:
        if self.recording:
            path = self.stop_recording()
            if path is not None:
                panel.notify("Recording saved", str(path), "green")
                try:
                    panel.client.send_file_download(Path(path).name, Path(path).read_bytes())
                except Exception as exc:
                    self._error(f"download: {exc}")
        else:
            text = panel.replay_path.value.strip() or time.strftime("whap-%Y%m%d-%H%M%S.whaprec")
            try:
                path = self.recording_path(text, for_writing=True)
                self.start_recording(path)
                panel.notify("Recording", f"to {path.name} in the recordings folder", "blue")
            except RecordingPathError as exc:
                panel.notify("Cannot record", str(exc), "red")
            except Exception as exc:
                panel.notify("Cannot record", f"{text}: {type(exc).__name__}", "red")
        self.request_sync()

    def recording_path(self, name: str, for_writing: bool = False) -> Path:
        """The file a recording name from the GUI stands for: a plain file name inside :attr:`recordings_dir`
        (no folders, no ``..``, not hidden; ``.whaprec`` added when missing). Reading: it must exist inside
        the folder after resolving symlinks. Writing: it must not exist yet (nothing is overwritten). Every
        refusal of a name for reading says the same, so the GUI cannot tell which files exist elsewhere.

        Raises:
            RecordingPathError: one message for reading (missing and forbidden alike), a precise one for writing.
        """
        name = str(name).strip()
        if not name.endswith(".whaprec"):
            name += ".whaprec"
        folder = self.recordings_dir
        missing = RecordingPathError(f"no recording named {name!r} in the recordings folder")
        plain = (name not in (".whaprec",) and not name.startswith(".") and "/" not in name and "\\" not in name
                 and "\x00" not in name and len(name) <= 200 and name.isprintable())
        if not plain:
            raise missing if not for_writing else RecordingPathError(
                "a recording name is a plain file name (no folders), saved in the recordings folder")
        path = folder / name
        if for_writing:
            folder.mkdir(parents=True, exist_ok=True)
            if path.exists() or path.is_symlink():
                raise RecordingPathError(f"{name!r} exists in the recordings folder; choose another name")
            if path.resolve().parent != folder.resolve():
                raise RecordingPathError("the recordings folder is not a plain folder")
            return path
        try:
            real, root = path.resolve(strict=True), folder.resolve(strict=True)
        except (OSError, RuntimeError):
            raise missing from None
        if real.parent != root or not real.is_file():
            raise missing
        return real

    def open_replay(self, path: str, panel) -> None:
        """Replay a recording: the loop pauses, the scene and plots follow the recording."""
        try:
            rec = self.recording_module.load_recording(self.recording_path(path))
        except RecordingPathError as exc:
            panel.notify("Cannot open recording", str(exc), "red")
            return
        except Exception as exc:
            panel.notify("Cannot open recording", f"{Path(path).name}: {exc}", "red")
            return
        if rec.frames == 0:
            panel.notify("Empty recording", path, "yellow")
            return
        self.loop.post(SetEnabled(False))  # leaving replay must not start the arm moving
        self.loop.pause(True)
        self.replay = Replay(self.recording_module.ReplayCursor(rec), rec, self.sim.skin.count)
        self.request_sync()

    def replay_play(self, playing: bool) -> None:
        r = self.replay
        if r is not None:
            r.cursor.play() if playing else r.cursor.pause()

    def replay_seek(self, t: float) -> None:
        r = self.replay
        if r is not None:
            r.cursor.seek_time(t)

    def close_replay(self) -> None:
        if self.replay is None:
            return
        self.replay = None
        self.scene.set_obstacles(self.obstacles)
        self.history.clear()
        self.loop.pause(False)
        self.request_sync()

    # --- loop thread ----------------------------------------------------------------------------------------
    def _on_snapshot(self, snap) -> None:
        """Control-loop subscriber: cheap book-keeping only (the UI thread does the viser work)."""
        self.ui_stats["loop_thread_cpu_s"] = time.thread_time()
        self.history.push(snap)
        if snap.events:
            with self._events_lock:
                self._events.extend(snap.events)
        rec = self.recorder
        if rec is not None:
            try:
                rec.append(snap)
            except Exception as exc:
                self.recorder = None
                self._error(f"recorder stopped: {exc}")

    # --- UI thread ------------------------------------------------------------------------------------------
    def _error(self, text: str) -> None:
        if len(self.errors) < 200:
            self.errors.append(text)

    def _ui_run(self) -> None:
        period = 1.0 / self.scene_hz
        plot_period = 1.0 / self.plot_hz
        next_t = time.perf_counter()
        last_plot = last_sync = 0.0
        last_snap = None
        window_start, window_n = time.perf_counter(), 0
        while not self._stop.is_set():
            now = time.perf_counter()
            try:
                self._process_events()
                replay = self.replay
                if replay is not None:
                    replay.advance(now, self.scene)
                snap = self.current_snapshot()
                if snap is not None and snap is not last_snap:
                    t0 = time.perf_counter()
                    self._update_scene(snap)
                    self.ui_stats["scene_update_ms"] = (time.perf_counter() - t0) * 1000
                    last_snap = snap
                    window_n += 1
                if now - last_plot >= plot_period:
                    last_plot = now
                    self._update_panels(snap)
                if now - last_sync >= 0.25 or self._sync_requested.is_set():
                    self._sync_requested.clear()
                    last_sync = now
                    self.sync_panels()
            except Exception as exc:  # never let the UI thread die
                self._error(f"ui: {type(exc).__name__}: {exc}")
            self.ui_stats["ui_thread_cpu_s"] = time.thread_time()
            if now - window_start >= 1.0:
                self.ui_stats["scene_hz"] = window_n / (now - window_start)
                window_start, window_n = now, 0
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:
                next_t = time.perf_counter()
                delay = 0.0
            self._stop.wait(max(delay, 0.0))

    def current_snapshot(self):
        if self.replay is not None:
            return self.replay.current()
        return self.loop.latest()

    def _process_events(self) -> None:
        with self._events_lock:
            events, self._events = self._events, []
        obstacles = None
        for ev in events:
            if ev and ev[0] == "obstacles":
                obstacles = ev[1]
        if obstacles is not None:
            self.obstacles = [o.copy() for o in obstacles]
            self.scene.set_obstacles(self.obstacles)
            for p in self._panel_list():
                p.refresh_obstacles()

    @staticmethod
    def _fault_masks(snap, m: int) -> tuple[np.ndarray, np.ndarray]:
        faulted = np.zeros(m, bool)
        bypassed = np.zeros(m, bool)
        for f in snap.faults or ():
            i = int(f[0])
            if 0 <= i < m:
                if len(f) >= 3 and f[2]:
                    bypassed[i] = True
                else:
                    faulted[i] = True
        return faulted, bypassed

    def _update_scene(self, snap) -> None:
        faulted, bypassed = self._fault_masks(snap, self.sim.skin.count)
        self.scene.update(snap.q, snap.readings, faulted, bypassed, snap.closest_points)
        self.scene.set_contact(getattr(snap, "contact", None))
        fv = getattr(self, "filter_view", None)
        if fv is not None and (fv.visible or fv._shown):
            fv.update(snap, self.scene._last_rgb, self.calibration.d_max)
            fv._shown = fv.visible

    def status_text(self, snap) -> str:
        st = self.loop.stats
        lines = []
        if self.replay is not None:
            lines.append(f"**REPLAY** {self.replay.describe()}")
        lines.append(f"**Control** {st.rate_hz:.0f} Hz · step {st.step_time_median_ms:.2f} ms "
                     f"(max {st.step_time_max_ms:.1f}) · overruns {st.overruns_per_s:.1f}/s")
        if snap is None:
            lines.append("waiting for the first step…")
            return "  \n".join(lines)
        clr = snap.clearance
        lines += clearance_status_lines(snap, self.sim.skin.names, self.calibration.d_min, self.calibration.d_max)
        op = self.loop.operator
        status = op.input_status
        speed = float(np.linalg.norm(snap.qd_applied))
        now = self.arbiter.clock()
        lines.append(f"**Motion** {'ENABLED' if op.enabled else 'off'} · input "
                     f"{input_status_line(self.arbiter.current(now), now)} · frame {self.arbiter.frame} · "
                     f"{snap.strategy} · |q̇| {speed:.2f} rad/s · t {snap.t:.1f} s")
        warn = []
        if snap.near_singular:
            warn.append("near singularity")
        if np.any(snap.at_limit):
            names = [self.sim.robot.joint_names[j] for j in np.flatnonzero(snap.at_limit)]
            warn.append("joint limit " + ", ".join(names))
        if snap.faults:
            items = []
            for f in snap.faults:
                name = self.sim.skin.names[int(f[0])] if 0 <= int(f[0]) < self.sim.skin.count else str(f[0])
                kind = f[1] if len(f) > 1 else "fault"
                items.append(f"{name} ({kind}{', BYPASSED' if len(f) > 2 and f[2] else ''})")
            warn.append("sensor fault " + ", ".join(items))
        if status in ("input lost", "rearm deadman", "rearm sliders", "no input"):
            hint = {"rearm sliders": " (move a slider to resume)", "rearm deadman": " (release and press the deadman)"}
            if self.arbiter.active_source == "sliders" and status in ("input lost", "no input"):
                hint[status] = " (the driver's embedded input page is silent: the sliders wait for its heartbeat)"
            warn.append(f"input: {status}{hint.get(status, '')}")
        if np.isfinite(clr) and clr <= self.calibration.d_min:
            warn.append(f"true clearance below d_min ({self.calibration.d_min * 1000:.0f} mm)")
        if self.loop.errors:
            warn.append(f"loop error: {self.loop.errors[-1]}")
        if warn:
            lines.append("⚠ " + " · ".join(warn))
        else:
            lines.append("no warnings")
        return "  \n".join(lines)

    def _fault_text(self, snap) -> str:
        if snap is None or not snap.faults:
            injected = self.injector.active if self.injector is not None else {}
            if injected:
                return "Injected: " + ", ".join(f"{self.sim.skin.names[i]} {k}" for i, (k, _) in injected.items())
            return "No faults."
        rows = []
        for f in snap.faults:
            i = int(f[0])
            rows.append(f"- {self.sim.skin.names[i]}: {f[1] if len(f) > 1 else 'fault'}"
                        f"{' — **bypassed** (ignored!)' if len(f) > 2 and f[2] else ' — fail-safe (d_min)'}")
        return "\n".join(rows)

    def _update_panels(self, snap) -> None:
        text = self.status_text(snap)
        fault_text = self._fault_text(snap) if self.faults_available else None
        replay = self.replay
        arrays = replay.plot_arrays(self.calibration) if replay is not None else self.history.arrays()
        version = None if replay is not None else self.history.version
        for p in self._panel_list():
            try:
                p.update_status(text, fault_text, getattr(snap, "contact", None))
                p.update_plots(arrays, version)
            except Exception as exc:
                self._error(f"panel update: {exc}")


class Replay:
    """Console-side replay state: a :class:`whap_console.io.recording.ReplayCursor` advanced by the UI thread."""

    def __init__(self, cursor, recording, m: int):
        self.cursor = cursor
        self.recording = recording
        self.m = m
        self._last_wall: float | None = None

    def advance(self, now: float, scene) -> None:
        if self._last_wall is not None:
            self.cursor.advance(now - self._last_wall)
        self._last_wall = now
        if self.cursor.obstacles_changed():
            scene.set_obstacles(self.cursor.obstacles())

    def current(self):
        return self.cursor.snapshot()

    @property
    def time(self) -> float:
        return self.cursor.time

    def describe(self) -> str:
        c = self.cursor
        name = self.recording.path.name if self.recording.path is not None else "recording"
        return (f"{name}: {c.time:.2f} / {self.recording.duration:.2f} s, "
                f"{'playing' if c.playing else 'paused'}")

    def plot_arrays(self, calibration, window_s: float = 8.0, rate_hz: float = 25.0) -> dict:
        rec, i = self.recording, self.cursor.index
        a = rec.arrays
        step = max(1, int(round(1.0 / (rate_hz * rec.dt))))
        lo = max(0, i - int(window_s / rec.dt))
        idx = np.arange(lo, i + 1)[::-1][::step][::-1]
        readings = a["readings"][idx]
        cal = rec.calibration()
        return dict(t=rec.elapsed()[idx], readings=readings, gain=a["gain"][idx], qd_ref=a["qd_ref"][idx],
                    qd_f=a["qd_filtered"][idx], clearance=a["clearance"][idx] * 1000.0,
                    nearest=np.min(cal.distance_estimate(readings), axis=1) * 1000.0)


# --- CLI entry ------------------------------------------------------------------------------------------------
def run_console(host: str = "127.0.0.1", port: int = 8080, input_port: int = 0, token: str | None = None,
                scenario=None, record=None, rate: float | None = None, no_token: bool = False,
                recordings: str | Path = "recordings") -> int:
    """Start the console, print its address, block until Ctrl-C (or SIGTERM), stop cleanly, return 0.

    Driving needs a token, as in Jupyter: ``token`` (``--token``) or else a fresh one per launch, printed in
    the link to open; ``no_token`` (``--no-token``) keeps the first browser driving without one.
    """
    if no_token:
        token = None
    elif not token:
        token = secrets.token_urlsafe(18)
    if not is_loopback(host):
        sys.stderr.write(f"whap-console: warning: binding {host!r} exposes the console beyond this machine"
                         + ("" if token else "; anyone who can reach it may drive the arm — drop --no-token")
                         + "\n")
    console = Console(host=host, port=port, input_port=input_port, token=token, scenario=scenario, record=record,
                      rate=rate, recordings_dir=recordings)
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):  # not the main thread
            old[sig] = signal.signal(sig, on_signal)
    try:
        console.start()
        if port and console.port != port:
            sys.stderr.write(f"whap-console: port {port} is busy, using {console.port}\n")
        sc = getattr(console, "scenario", None)
        scene = f"scenario {sc.name} ({sc.source})" if sc is not None else "the built-in PUMA 560 + 60 mm pipe scene"
        if token:
            print(f"whap-console: {scene} — open {console.open_url()}  (to drive: it sets the token and shows the "
                  f"console at {console.url}; without it a browser may only view; Ctrl-C stops)", flush=True)
        else:
            print(f"whap-console: {scene} — open {console.url}  (no token: the first browser drives; Ctrl-C stops)",
                  flush=True)
        if host in _WILDCARD:
            print(f"whap-console: from other machines: "
                  f"{console.open_url(console.public_host) if token else f'http://{console.public_host}:{console.port}'}",
                  flush=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        recording = console.recorder.path if console.recorder is not None else None
        console.stop()
        for sig, h in old.items():
            signal.signal(sig, h)
    if recording is not None and getattr(console, "saved_recording", None) is not None:
        print(f"whap-console: recording saved to {console.saved_recording}", flush=True)
    print("whap-console: stopped", flush=True)
    return 0

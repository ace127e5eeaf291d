// whap-console operator input page (see input.html). No dependencies, no external resources.
//
// Every SEND_MS (about 100 Hz) it sends, over ws://<this host:port>/ws:
//   {"type":"gamepad","seq","id","mapping","axes":[<=16],"buttons":[<=32]}  while a pad is connected
//   {"type":"keyboard","seq","keys":[codes]}                               while this page has focus
//   {"type":"page","hidden","focused","gamepad"}                          when one of these changes
// The send loop is clocked by the heartbeat worker's {tick} messages, not by a timer of this page and not by
// requestAnimationFrame: a cross-origin iframe scrolled out of view gets its timers throttled (Chromium: 1 Hz).
// The server sends Origin-Agent-Cluster, so Chromium gives this page its own process: embedded in the console,
// it no longer shares a main thread with software-rendered WebGL (which held it to ~2 Hz, issue 17).
// This page only shows the device, its live axes and what the console does with them: Take control, the input
// source and STOP are the console panel's (one set of controls).
// and, from the heartbeat worker (heartbeat.js, its own thread and websocket) at 50 Hz whatever the devices do:
//   {"type":"heartbeat","seq"}   the page is alive: the console's sliders count only while the driver's page
//                                 beats (a frozen browser, a sleeping laptop: silence > 200 ms stops the arm).
// This page pings the worker every PING_MS; the worker stops beating when the pings stop for 1 s (a hung page).
// Without Worker support the page beats itself every BEAT_MS.
// Frames are sent even when nothing changed: the server's watchdog (100 ms, server clock) treats silence as
// "input lost". When the pad disconnects or the page loses focus the corresponding stream simply stops.
// The deadman (pad button from the server's config, or Shift/Space) must be held for any motion; the server
// decides, this page only displays.
(() => {
  "use strict";

  const SEND_MS = 10;               // ~100 Hz: stays above the required 50 Hz even when timers are throttled
  const BEAT_MS = 20;               // 50 Hz heartbeat (the server needs >= 20 Hz: its timeout is 200 ms)
  const PING_MS = 100;              // page -> heartbeat worker
  const DRAW_MS = 40;               // display refresh
  const MAX_BUFFERED = 8192;        // bytes queued in the socket: above this, drop frames instead of queueing stale ones
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  const link = params.get("link");
  const TWIST = ["vx", "vy", "vz", "wx", "wy", "wz"];

  const st = {
    ws: null, connected: false, config: null, status: null, role: "viewer",
    seq: 0, keys: new Set(), running: true, timer: null, beatTimer: null, beats: 0, worker: null, reconnectMs: 250,
    sentTimes: [], sent: 0, pad: null, lastError: "", lastTick: 0, ticks: 0, pageState: "", lastPing: 0,
  };
  const embedded = (() => { try { return window.top !== window.self; } catch (e) { return true; } })();
  const $ = (id) => document.getElementById(id);

  // ------------------------------------------------------------------ websocket
  function wsUrl() {
    const q = new URLSearchParams();
    if (link) q.set("link", link);
    if (token) q.set("token", token);
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const qs = q.toString();
    return `${proto}//${location.host}/ws` + (qs ? "?" + qs : "");
  }

  function connect() {
    let ws;
    try { ws = new WebSocket(wsUrl()); } catch (e) { scheduleReconnect(); return; }
    st.ws = ws;
    setPill("conn", "connecting", "off");
    ws.onopen = () => {
      st.connected = true; st.reconnectMs = 250;
      setPill("conn", "connected", "on");
      send({ type: "hello", token: token || null });
      st.pageState = "";   // report the page state afresh on this socket
    };
    ws.onmessage = (ev) => {
      let m;
      try { m = JSON.parse(ev.data); } catch (e) { return; }
      if (!m || typeof m !== "object") return;
      if (m.type === "config") { st.config = m; st.role = m.role; }
      else if (m.type === "status") {
        st.status = m; st.role = m.role;
        if (!st.running) draw();    // the send loop (which draws) is paused: show what the server says anyway
      }
      else if (m.type === "reply" && !m.ok) { st.lastError = `${m.request} refused`; }
      else if (m.type === "reply") { st.lastError = ""; }
    };
    ws.onclose = () => {
      st.connected = false; st.ws = null; st.status = null;
      setPill("conn", "disconnected", "bad");
      scheduleReconnect();
    };
    ws.onerror = () => {};
  }

  function scheduleReconnect() {
    setTimeout(connect, st.reconnectMs);
    st.reconnectMs = Math.min(2000, st.reconnectMs * 2);
  }

  function send(obj) {
    const ws = st.ws;
    if (!ws || ws.readyState !== 1) return false;
    if (ws.bufferedAmount > MAX_BUFFERED) return false;   // a stalled link: never deliver stale input later
    ws.send(JSON.stringify(obj));
    return true;
  }

  // ------------------------------------------------------------------ devices
  function readPads() {
    if (!navigator.getGamepads) return [];
    try { return Array.from(navigator.getGamepads() || []); } catch (e) { return []; }  // SecurityError: policy
  }

  function firstPad() {
    for (const p of readPads()) if (p && p.connected) return p;
    return null;
  }

  const printable = (s, n) => String(s == null ? "" : s).replace(/[^\x20-\x7E]/g, "?").slice(0, n);

  function padSample(p) {
    const axes = Array.from(p.axes || []).slice(0, 16).map(Number);
    const buttons = Array.from(p.buttons || []).slice(0, 32).map((b) => {
      if (typeof b === "number") return b;
      const v = Number(b && b.value);
      return b && b.pressed && !(v > 0) ? 1 : v;
    });
    return { id: printable(p.id, 128), mapping: printable(p.mapping, 32), axes, buttons };
  }

  function pageState() {           // why input may stop: tell the server on every change
    const s = { type: "page", hidden: !!document.hidden, focused: document.hasFocus(), gamepad: !!st.pad };
    const key = JSON.stringify(s);
    if (key !== st.pageState && send(s)) st.pageState = key;
  }

  function onTick() {               // from the worker's clock: coalesce a burst queued while this thread was busy
    const now = performance.now();
    if (now - st.lastTick < SEND_MS / 2) return;
    st.lastTick = now;
    st.ticks++;
    if (st.worker !== null && now - st.lastPing >= PING_MS) { st.lastPing = now; st.worker.postMessage(0); }
    tick();
  }

  function tick() {
    if (!st.running) return;
    const p = firstPad();
    st.pad = p ? padSample(p) : null;
    if (st.config) pageState();
    let sent = false;
    if (st.pad) {
      sent = send({ type: "gamepad", seq: st.seq++, id: st.pad.id, mapping: st.pad.mapping,
                    axes: st.pad.axes, buttons: st.pad.buttons }) || sent;
    }
    if (st.config && document.hasFocus()) {
      sent = send({ type: "keyboard", seq: st.seq++, keys: Array.from(st.keys) }) || sent;
    }
    if (st.seq > 2 ** 52) st.seq = 0;
    if (sent) {
      const now = performance.now();
      st.sent++;
      st.sentTimes.push(now);
      while (st.sentTimes.length && now - st.sentTimes[0] > 1000) st.sentTimes.shift();
    }
    const t = performance.now();
    if (t - (st.lastDraw || 0) >= DRAW_MS) { st.lastDraw = t; draw(); }   // the display at ~25 Hz is plenty
  }

  function beat() {                 // fallback without a worker
    if (!st.running || !st.config) return;
    if (send({ type: "heartbeat", seq: st.seq++ })) st.beats++;
  }

  function startWorker() {
    if (st.worker !== null) { st.worker.postMessage({ start: true }); return true; }
    if (typeof Worker === "undefined") return false;
    try { st.worker = new Worker("heartbeat.js"); } catch (e) { return false; }
    st.worker.onmessage = (e) => {
      if (!e.data) return;
      if (e.data.tick !== undefined) onTick();
      if (e.data.beats) st.beats = e.data.beats;
    };
    st.worker.postMessage({ url: wsUrl(), clock: SEND_MS });
    return true;
  }

  function startLoop() {
    st.running = true;
    if (st.beatTimer === null) {
      // with a worker: its ticks clock the send loop (and ping it); the page's own timer only pings it (a page
      // that hangs stops pinging: the worker stops beating). Without one: this page's timers do everything.
      if (startWorker()) st.beatTimer = setInterval(() => st.worker.postMessage(0), PING_MS);
      else { st.beatTimer = setInterval(beat, BEAT_MS); st.timer = setInterval(tick, SEND_MS); }
    }
  }

  function stopLoop() {
    st.running = false;
    if (st.timer !== null) { clearInterval(st.timer); st.timer = null; }
    if (st.beatTimer !== null) { clearInterval(st.beatTimer); st.beatTimer = null; }
    if (st.worker !== null) st.worker.postMessage({ stop: true });
    st.keys.clear();
    draw();
  }

  // ------------------------------------------------------------------ keyboard
  function jogKeys() { return new Set(st.config ? st.config.keys : []); }
  function dropShift(e) { if (!e.shiftKey) { st.keys.delete("ShiftLeft"); st.keys.delete("ShiftRight"); } }

  window.addEventListener("keydown", (e) => {
    dropShift(e);
    if (e.metaKey || e.ctrlKey || e.altKey) return;     // shortcuts; also macOS eats key-ups while Cmd is held
    if (!jogKeys().has(e.code)) return;
    e.preventDefault();                                  // Space would scroll
    st.keys.add(e.code);
  }, true);
  window.addEventListener("keyup", (e) => {
    if (st.keys.delete(e.code)) e.preventDefault();
    dropShift(e);
  }, true);
  window.addEventListener("mousemove", dropShift, true);
  window.addEventListener("blur", () => st.keys.clear());
  document.addEventListener("visibilitychange", () => { if (document.hidden) st.keys.clear(); });

  // ------------------------------------------------------------------ page state
  window.addEventListener("focus", pageState);
  window.addEventListener("blur", pageState);
  document.addEventListener("visibilitychange", pageState);

  // ------------------------------------------------------------------ the way back to the controls
  function controlsHint() {
    const el = $("controls");
    if (!el || !st.config || el.dataset.done) return;
    el.dataset.done = "1";
    const stop = `pad button ${st.config.stop_button}` + (st.config.stop_key ? ` or key ${st.config.stop_key.replace(/^Key/, "")}` : "");
    if (embedded || !st.config.console_url) {
      el.textContent = `Take control, input source and STOP are in the console panel${embedded ? " above (Control, Motion)" : ""}. Stop also: ${stop}.`;
    } else {
      el.textContent = `Take control, input source and STOP are in the console: `;
      const a = document.createElement("a");
      a.textContent = "open the console";
      a.href = st.config.console_url;
      a.target = "_top";
      a.rel = "noopener";
      el.append(a, document.createTextNode(`. Stop also: ${stop}.`));
    }
  }

  // ------------------------------------------------------------------ display
  function setPill(id, text, cls) {
    const el = $(id);
    if (!el) return;
    el.textContent = text;
    el.className = "pill " + (cls || "");
  }

  function bars(container, labels) {
    if (container.childElementCount === labels.length * 3) return;
    container.textContent = "";
    for (const l of labels) {
      const name = document.createElement("span"); name.textContent = l;
      const bar = document.createElement("div"); bar.className = "bar";
      const fill = document.createElement("div"); fill.className = "fill"; bar.appendChild(fill);
      const num = document.createElement("span"); num.className = "num";
      container.append(name, bar, num);
    }
  }

  function setBars(container, values) {
    const kids = container.children;
    for (let i = 0; i < values.length; i++) {
      const v = Math.max(-1, Math.min(1, Number(values[i]) || 0));
      const fill = kids[3 * i + 1].firstChild;
      fill.style.left = (v >= 0 ? 50 : 50 + 50 * v) + "%";
      fill.style.width = Math.abs(50 * v) + "%";
      kids[3 * i + 2].textContent = v.toFixed(2);
    }
  }

  function padDeadman() {
    if (!st.pad || !st.config) return false;
    return (st.pad.buttons[st.config.deadman_button] || 0) > 0.5;
  }

  function keyDeadman() {
    if (!st.config) return false;
    return st.config.deadman_keys.some((k) => st.keys.has(k));
  }

  function draw() {
    const cfg = st.config, s = st.status;
    setPill("role", st.role, st.role === "driver" ? "on" : "");
    controlsHint();
    if (s) {
      const cls = s.status === "driving" ? "on" : (s.status === "input lost" || s.status === "stopped") ? "bad" : "warn";
      setPill("status", `${s.source}: ${s.status}`, cls);
      setPill("frame", s.frame, "");
      bars($("twist"), TWIST);
      setBars($("twist"), s.twist);
      // the stream rate as the server measures it, against what its watchdog needs
      if (s.rate_hz !== null && s.rate_hz !== undefined) {
        const low = (s.needs_hz > 0 && s.rate_hz < s.needs_hz) || !!s.lost_reason;
        setPill("srv-rate", `${Math.round(s.rate_hz)} Hz (watchdog needs ≥ ${Math.round(s.needs_hz)} Hz)`, low ? "bad" : "on");
      } else {
        setPill("srv-rate", "not driving", "off");
      }
      $("lost").hidden = !s.lost_reason;
      $("lost").textContent = s.lost_reason ? `input lost: ${s.lost_reason}` : "";
      const tk = s.takeover;
      $("takeover").hidden = !(tk && (tk.asked || tk.asking));
      if (tk && tk.asked) $("takeover").textContent = `Another browser asks to drive: press “Keep control” in the panel within ${tk.remaining_s.toFixed(1)} s, or Release.`;
      else if (tk && tk.asking) $("takeover").textContent = `Asked the driver: you drive in ${tk.remaining_s.toFixed(1)} s unless they keep control.`;
    } else {
      setPill("srv-rate", "-", "off");
    }
    const dm = padDeadman() || keyDeadman();
    setPill("deadman", dm ? "held" : "released", dm ? "on" : "off");
    if (cfg) $("deadman-hint").textContent = `pad button ${cfg.deadman_button} or ${cfg.deadman_keys.join("/")}`;

    const warn = [];
    if (!window.isSecureContext) warn.push("not a secure context (use http://localhost or https): the browser may hide gamepads; keyboard still works");
    if (!st.running) warn.push("streaming paused");
    if (st.lastError) warn.push(st.lastError);
    if (st.pad && st.pad.mapping !== "standard") warn.push(`pad mapping is "${st.pad.mapping || "non-standard"}": buttons/axes may be numbered differently`);
    $("warn").hidden = warn.length === 0;
    $("warn").textContent = warn.join(" | ");

    if (st.pad) {
      $("pad").textContent = st.pad.id;
      const axes = $("axes");
      bars(axes, st.pad.axes.map((_, i) => "a" + i));
      setBars(axes, st.pad.axes);
      const btns = $("buttons");
      if (btns.childElementCount !== st.pad.buttons.length) {
        btns.textContent = "";
        st.pad.buttons.forEach((_, i) => {
          const b = document.createElement("span"); b.className = "btn"; b.textContent = i; btns.appendChild(b);
        });
      }
      st.pad.buttons.forEach((v, i) => {
        const el = btns.children[i];
        el.className = "btn" + (v > 0.5 ? " pressed" : "") + (cfg && i === cfg.deadman_button ? " deadman" : "");
      });
    } else {
      $("pad").textContent = "no gamepad - press a button on it";
      $("axes").textContent = ""; $("buttons").textContent = "";
    }
    $("keys").textContent = st.keys.size ? Array.from(st.keys).join(" ") : (document.hasFocus() ? "-" : "(page not focused)");
    $("rate").textContent = `this page sends ${st.sentTimes.length} Hz`;
    if (s) $("counts").textContent = ` · received ${s.frames}, rejected ${s.rejected}`;
  }

  // Test / debugging hook: stop() halts streaming (the socket stays open, so the server's watchdog must act).
  window.__whapInput = {
    stop: stopLoop,
    start: startLoop,
    get sent() { return st.sent; },
    get ticks() { return st.ticks; },
    get sendRate() { return st.sentTimes.length; },
    get beats() { return st.beats; },
    get connected() { return st.connected; },
    get config() { return st.config; },
    get status() { return st.status; },
  };

  function init() {
    connect();
    startLoop();
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();

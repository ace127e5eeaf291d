// whap-console heartbeat worker (started by input.js). No dependencies.
//
// 1. Heartbeat. The console's sliders count only while the driver's page proves it is alive: this worker sends
//    {"type":"heartbeat","seq"} every BEAT_MS (50 Hz) on its own websocket to the input server. It runs on its
//    own thread, so a page whose main thread is busy still beats; it stops beating when the page has not pinged
//    it for PAGE_MS (a hung page), and it stops with the browser: a frozen or sleeping browser, or a dead
//    network, is silence at the server, which zeroes the sliders after 200 ms.
// 2. Clock. After {clock: ms} it posts {tick: n} to the page every ms: the page's send loop runs on these
//    messages instead of its own setInterval, because browsers throttle timers of a cross-origin iframe that is
//    scrolled out of view (Chromium: to 1 Hz), but not a worker's timers nor the messages it posts. The page
//    coalesces ticks that arrive in a burst after its main thread was busy.
"use strict";

const BEAT_MS = 20;
const PAGE_MS = 1000;
let url = null, ws = null, seq = 0, lastPing = 0, stopped = false, beats = 0, clock = null, ticks = 0;

function open() {
  if (url === null) return;
  try { ws = new WebSocket(url); } catch (e) { ws = null; setTimeout(open, 500); return; }
  ws.onmessage = () => {};
  ws.onclose = () => { ws = null; setTimeout(open, 500); };
  ws.onerror = () => {};
}

onmessage = (e) => {
  const m = e.data || {};
  if (m.url && url === null) { url = m.url; open(); }
  if (m.clock && clock === null) {
    clock = setInterval(() => { if (!stopped) postMessage({ tick: ticks++ }); }, Math.max(4, Number(m.clock)));
  }
  // stop: silence with the socket left open (closing one of the driver's connections resets its streams)
  if (m.stop) stopped = true;
  if (m.start) { stopped = false; if (!ws) open(); }
  lastPing = performance.now();
};

setInterval(() => {
  if (stopped || !ws || ws.readyState !== 1) return;
  if (performance.now() - lastPing > PAGE_MS) return;   // the page has hung: stop vouching for it
  if (ws.bufferedAmount > 4096) return;                 // a stalled link: never queue stale beats
  ws.send(JSON.stringify({ type: "heartbeat", seq: seq++ }));
  if (seq > 2 ** 52) seq = 0;
  beats++;
  if (beats % 50 === 0) postMessage({ beats });
}, BEAT_MS);

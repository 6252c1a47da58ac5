// The nao-session screen page: shows what the runtime commands and reports what it presented.
// Protocol and design: runtime/screens/browser.py and docs/screens.md.
"use strict";

const SCREEN = location.pathname.split("/").filter(Boolean).pop();
const TOKEN = new URLSearchParams(location.search).get("token") || "";
const QUERY = TOKEN ? `?token=${encodeURIComponent(TOKEN)}` : "";
const IMAGE_EXT = /\.(png|jpe?g|webp|gif)$/i;
const SYNC_SAMPLES = 30;        // the fastest of the last 30 pings (about half a minute) sets the offset
const SYNC_BURST = 20;          // pings in the first half second after connecting
const REPLACED = 4001;          // a newer page took this screen: wait as a standby until it is free
const WATCHDOG_MS = 1500;       // the runtime beats every 0.5 s: silent this long = gone, go black
const RECONNECT_MS = 1000;
const STANDBY_MS = 2000;        // how often a replaced page asks whether the screen is free again
const PAGE_ID = Math.random().toString(36).slice(2, 10);   // tells the runtime which connections are ours

const stage = document.getElementById("stage");
const pattern = document.getElementById("pattern");
const dim = document.getElementById("dim");
const waiting = document.getElementById("waiting");

const page = {
  ws: null,
  config: { brightness: 1, jatt_sound: "screen_speakers", max_videos: 6, keep: [] },
  sync: { samples: [], offset: null, rtt: null },   // session_ms = page_ms + offset
  synced: null,       // resolves once the connection's first burst of pings is answered (or after 1 s)
  pending: [],        // reports waiting for the first clock sync
  cache: new Map(),   // media -> { media, kind, el, ready, used, url }
  used: 0,
  visualSeq: 0,       // bumps on every command that changes what is shown
  z: 1,
  clip: null,         // { item, cmd } of the current clip
  audio: null,        // AudioContext, created when panning is first needed
  soundBlocked: false,
  conn: 0,            // connection attempts so far (the runtime keeps only our newest)
  heardAt: 0,         // performance.now() of the last message from the runtime (or of the attempt)
  watchedAt: 0,       // the watchdog's previous tick
  live: false,        // showing what the runtime commands (false: blacked out, waiting for it)
  retired: false,     // replaced by a newer page: ask as a standby (taken back only when the screen is free)
  lost: null,         // why and when we blacked out, told to the runtime once it is back
  lastCommand: null,  // { op, id } of the last command received
};

// --- connection, watchdog and clock sync -------------------------------------------------------
// The runtime must be heard at least every WATCHDOG_MS (it beats every 0.5 s). When the socket
// closes or the runtime falls silent (killed, hung, cable out) the page blacks out at once —
// black, every clip paused and muted, pending reports dropped — and keeps reconnecting; the
// runtime restores the current state when it is back.
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const standby = page.retired ? "&standby=1" : "";
  const query = `${QUERY ? `${QUERY}&` : "?"}page=${PAGE_ID}&conn=${++page.conn}${standby}`;
  const ws = new WebSocket(`${proto}://${location.host}/ws/${SCREEN}${query}`);
  page.ws = ws;
  page.heardAt = performance.now();   // an attempt that hangs counts as silence too
  ws.onopen = () => {
    page.sync = { samples: [], offset: null, rtt: null };
    // A quick first estimate, then one ping a second. Media are reported loaded only once the
    // burst is answered: the session's first still follows at once, and its report is only as
    // exact as the best ping by then (half its round trip).
    page.synced = new Promise((resolve) => { page.sync.burstDone = resolve; setTimeout(resolve, 1000); });
    for (let i = 0; i < SYNC_BURST; i++) setTimeout(ping, i * 25);
  };
  ws.onmessage = (ev) => {
    const now = performance.now();
    page.heardAt = now;
    let msg;
    try { msg = JSON.parse(ev.data); } catch (e) { return; }
    handle(msg, now);
  };
  ws.onclose = (ev) => {
    if (page.ws !== ws) return;          // a socket we already gave up on
    page.ws = null;
    blackout(`the connection to the runtime closed (code ${ev.code})`);
    if (ev.code === 1000 || ev.code === 1001) page.lost = null;   // an orderly end: nothing to tell
    if (ev.code === REPLACED) page.retired = true;
    setTimeout(connect, page.retired ? STANDBY_MS : RECONNECT_MS);
  };
}

function abandon(ws, why) {
  ws.onopen = ws.onmessage = ws.onclose = null;
  try { ws.close(); } catch (e) { /* closing a socket that never opened */ }
  page.ws = null;
  blackout(why);
  setTimeout(connect, RECONNECT_MS);
}

function watchdog() {
  const now = performance.now();
  const late = now - page.watchedAt > WATCHDOG_MS;   // this page itself was frozen: give the
  page.watchedAt = now;                              // runtime's queued messages a chance first
  if (late) { page.heardAt = Math.max(page.heardAt, now - WATCHDOG_MS / 2); return; }
  if (page.ws && now - page.heardAt > WATCHDOG_MS) {
    abandon(page.ws, `the runtime was silent for ${Math.round(now - page.heardAt)} ms`);
  }
}

function blackout(why) {
  if (!page.live) return;
  page.live = false;
  ++page.visualSeq;                    // commands still loading must not show anything
  showOnly(null);
  quietOtherVideos(null);
  if (page.audio && page.audio.state === "running") page.audio.suspend().catch(() => {});
  page.pending = [];                   // nobody is listening for these
  page.lost = { why, at: Date.now() };
}

function back() {
  page.live = true;
  if (page.audio && page.audio.state === "suspended") page.audio.resume().catch(() => {});
  if (page.lost) {
    const s = ((Date.now() - page.lost.at) / 1000).toFixed(1);
    log("warning", `the page went black for ${s} s: ${page.lost.why}`);
    page.lost = null;
  }
}

function send(msg) {
  if (page.ws && page.ws.readyState === WebSocket.OPEN) page.ws.send(JSON.stringify(msg));
}

function ping() { send({ type: "ping", page_ms: performance.now() }); }

function onPong(msg, now) {
  const rtt = now - msg.page_ms;
  const offset = msg.server_ms - (msg.page_ms + now) / 2;
  const s = page.sync;
  s.samples.push({ rtt, offset });
  if (s.samples.length > SYNC_SAMPLES) s.samples.shift();
  const best = s.samples.reduce((a, b) => (a.rtt <= b.rtt ? a : b));
  s.offset = best.offset;
  s.rtt = best.rtt;
  if (s.samples.length >= SYNC_BURST && s.burstDone) s.burstDone();
  const waitingReports = page.pending.splice(0);
  waitingReports.forEach((r) => report(...r));
}

function log(level, text, media) {
  const msg = { type: "log", level, text };
  if (media) msg.media = media;
  send(msg);
}

// report(kind, cmd, atPageMs, extra): what was presented, on the session clock.
function report(kind, cmd, at, extra = {}) {
  if (!page.live) return;              // blacked out: what was in flight is void
  if (page.sync.offset === null) { page.pending.push([kind, cmd, at, extra]); return; }
  const presentedMs = at + page.sync.offset;
  send({
    type: "report", kind, command_id: cmd.id, presented_at: presentedMs / 1000,
    latency_ms: presentedMs - cmd.sent_at * 1000, page_ms: at - cmd.received_ms,
    sync_rtt_ms: page.sync.rtt, restored: !!cmd.restored, ...extra,
  });
}

// --- messages ---------------------------------------------------------------------------------
function handle(msg, now) {
  switch (msg.type) {
    case "hello": return onHello(msg);
    case "pong": return onPong(msg, now);
    case "echo": return send({ type: "echo", n: msg.n });
    case "preload": return preload(msg.media, msg.keep);
    case "cmd":
      msg.received_ms = now;
      page.lastCommand = { op: msg.op, id: msg.id };
      return command(msg).catch((e) => log("error", `${msg.op}: ${e && e.message ? e.message : e}`,
                                           msg.args && msg.args.media));
    default: return undefined;
  }
}

function onHello(msg) {
  page.retired = false;                // the screen is ours (again)
  if (page.config.instance && page.config.instance !== msg.instance) dropCache();   // a new session
  page.config = { ...page.config, ...msg };
  dim.style.opacity = String(Math.max(0, Math.min(1, 1 - Number(msg.brightness))));
  waiting.classList.add("gone");
  back();
  document.title = `nao-session ${SCREEN} screen`;
  preload(msg.preload || [], msg.keep || []);
  keepAwake();
}

function command(cmd) {
  const a = cmd.args || {};
  switch (cmd.op) {
    case "image": return showImage(cmd, a);
    case "black": return showBlack(cmd);
    case "clip": return playClip(cmd, a);
    case "stop": return stopClip(cmd);
    case "unmute": return unmute(cmd, a);
    case "preload": return preload([a.media], []);
    case "pattern": return showPattern(cmd);
    default: log("warning", `unknown op ${cmd.op}`); return Promise.resolve();
  }
}

// --- media cache and preloading ---------------------------------------------------------------
function kindOf(media) { return IMAGE_EXT.test(media) ? "image" : "video"; }

function mediaUrl(media) { return `/media/${media.split("/").map(encodeURIComponent).join("/")}${QUERY}`; }

function load(media) {
  let item = page.cache.get(media);
  if (!item) {
    item = { media, kind: kindOf(media), el: null, url: null, used: 0 };
    item.ready = fetchMedia(item).catch((e) => { forget(item); throw e; });
    page.cache.set(media, item);
    evict();
  }
  item.used = ++page.used;
  return item.ready.then(() => item);
}

function isReady(media) {
  const item = page.cache.get(media);
  return !!(item && item.el);
}

async function fetchMedia(item) {
  const resp = await fetch(mediaUrl(item.media));
  if (!resp.ok) throw new Error(`${item.media}: HTTP ${resp.status}`);
  item.url = URL.createObjectURL(await resp.blob());   // the whole file is here: nothing loads later
  const el = item.kind === "image" ? await decodedImage(item.url) : await loadedVideo(item.url);
  el.classList.add("layer");
  el.dataset.media = item.media;
  stage.appendChild(el);
  item.el = el;
}

async function decodedImage(url) {
  const img = new Image();
  img.src = url;
  await img.decode();
  return img;
}

function loadedVideo(url) {
  return new Promise((resolve, reject) => {
    const v = document.createElement("video");
    v.preload = "auto";
    v.muted = true;
    v.playsInline = true;
    v.disableRemotePlayback = true;
    v.onerror = () => reject(new Error(`cannot decode video (${v.error ? v.error.message || v.error.code : "?"})`));
    v.addEventListener("canplaythrough", () => resolve(v), { once: true });
    v.src = url;
  });
}

// Each preloaded medium is reported once it is fetched, decoded and in the page, a frame has been
// painted since (a still's transparent layer is then rastered, and the page's own work on the new
// element is done) and the clock is in step (the first burst of pings answered); again to every
// new connection that asks for it: the session waits for the first part's before its greeting.
// Loading starts after the next two frames (or 100 ms, for a page that is not being painted): the
// runtime sends a command's preloads right after the command, and their fetching and decoding
// must not delay the paint that presents it.
function preload(media, keep) {
  if (keep) page.config.keep = keep;
  const start = () => {
    for (const m of media || []) {
      if (!m) continue;
      load(m)
        .then(() => Promise.all([settled(), page.synced]))
        .then(() => send({ type: "loaded", media: m }), (e) => log("error", `preload: ${e.message}`, m));
    }
  };
  settled().then(start);
}

function forget(item) {
  if (page.cache.get(item.media) === item) page.cache.delete(item.media);
  if (item.el) {
    item.el.remove();
    if (item.kind === "video") { item.el.removeAttribute("src"); item.el.load(); }
  }
  if (item.url) URL.revokeObjectURL(item.url);
}

function dropCache() {
  for (const item of [...page.cache.values()]) {
    if (!(item.el && item.el.classList.contains("on"))) forget(item);
  }
}

function evict() {
  const keep = new Set(page.config.keep || []);
  const videos = [...page.cache.values()].filter((i) => i.kind === "video" && !keep.has(i.media));
  const excess = videos.length - page.config.max_videos;
  if (excess <= 0) return;
  videos.filter((i) => i.el && !i.el.classList.contains("on") && (!page.clip || page.clip.item !== i))
    .sort((a, b) => a.used - b.used).slice(0, excess).forEach(forget);
}

// --- presentation -------------------------------------------------------------------------------
// The change is on screen when the frame that carries it has been painted: the timestamp of the
// second animation frame after the change is the presentation time of the first one.
function afterPaint() {
  return new Promise((resolve) => requestAnimationFrame(() => requestAnimationFrame(resolve)));
}

// After a paint, or after 100 ms on a page that is not being painted (hidden, minimised).
function settled() {
  return Promise.race([afterPaint(), new Promise((resolve) => setTimeout(resolve, 100))]);
}

function raise(el) { el.style.zIndex = String(++page.z); el.classList.add("on"); }

function showOnly(el) {
  for (const other of stage.children) if (other !== el) other.classList.remove("on");
  pattern.classList.remove("on");
  if (el) raise(el);
}

function quietOtherVideos(keepEl) {
  for (const item of page.cache.values()) {
    if (item.kind !== "video" || !item.el || item.el === keepEl) continue;
    const v = item.el;
    if (!v.paused) v.pause();
    v.muted = true;
    v.onended = null;
    if (v.currentTime !== 0 && !v.classList.contains("on")) v.currentTime = 0;  // ready again at its first frame
  }
  if (!keepEl) page.clip = null;
}

async function showImage(cmd, a) {
  const seq = ++page.visualSeq;
  const item = await load(a.media);
  if (seq !== page.visualSeq) return;           // a newer command came while this one loaded
  showOnly(item.el);
  quietOtherVideos(null);
  const at = await afterPaint();
  report("image_shown", cmd, at, { media: a.media });
}

async function showBlack(cmd) {
  ++page.visualSeq;
  showOnly(null);
  quietOtherVideos(null);
  const at = await afterPaint();
  report("black_shown", cmd, at);
}

function showPattern(cmd) {
  ++page.visualSeq;
  showOnly(null);
  quietOtherVideos(null);
  drawPattern();
  pattern.classList.add("on");
  return afterPaint().then((at) => report("pattern_shown", cmd, at));
}

function seek(v, t) {
  return new Promise((resolve) => {
    if (Math.abs(v.currentTime - t) < 1e-3) { resolve(); return; }
    v.addEventListener("seeked", () => resolve(), { once: true });
    v.currentTime = t;
  });
}

function firstFrame(v) {
  return new Promise((resolve) => {
    if (v.requestVideoFrameCallback) v.requestVideoFrameCallback((now, meta) => resolve(meta));
    else requestAnimationFrame((ts) => resolve({ expectedDisplayTime: ts, mediaTime: v.currentTime }));
  });
}

async function playClip(cmd, a) {
  const seq = ++page.visualSeq;
  if (!isReady(a.media) && a.still && isReady(a.still)) {
    showOnly(page.cache.get(a.still).el);      // the clip's first frame as a still while it loads
  }
  const item = await load(a.media);
  if (seq !== page.visualSeq) return;
  const v = item.el;
  quietOtherVideos(v);
  if (!v.paused) v.pause();
  v.loop = !!a.loop;
  const from = Math.max(0, Math.min(Number(a.from_s || 0), (v.duration || 0) - 0.05));
  await seek(v, from);
  if (seq !== page.visualSeq) return;
  page.clip = { item, cmd };
  setAudio(v, !!a.muted, a.pan);
  v.onended = (ev) => {
    if (page.clip && page.clip.item === item && page.clip.cmd === cmd) {
      report("clip_ended", cmd, ev.timeStamp, { media: a.media, position_s: v.currentTime });
    }
  };
  raise(v);                                     // on top; its current frame is the start frame
  if (a.hold) {
    const at = await afterPaint();
    if (seq !== page.visualSeq) return;
    showOnly(v);
    report("clip_stopped", cmd, at, { media: a.media, position_s: v.currentTime, paused: true });
    return;
  }
  const shown = afterPaint();
  let meta = null;
  firstFrame(v).then((m) => { meta = m; });
  await playSafely(v);
  const paintedAt = await shown;
  if (seq !== page.visualSeq) return;
  showOnly(v);
  // The start frame is on screen from the first paint after raising the element (Chromium's
  // first video-frame callback after play() is usually for the next frame). When the callback
  // did come first, for the start frame itself, its expected display time is the better figure.
  const exact = meta !== null && meta.mediaTime !== undefined && meta.mediaTime - from < 0.02;
  const at = exact ? Math.min(meta.expectedDisplayTime, paintedAt) : paintedAt;
  report("clip_started", cmd, at, {
    media: a.media, muted: v.muted, paused: v.paused, loop: v.loop, pan: a.pan ?? null,
    position_s: from, sound_blocked: page.soundBlocked && !a.muted, frame_source: exact ? "video_frame" : "paint",
  });
}

async function playSafely(v) {
  try {
    await v.play();
  } catch (e) {
    if (e.name === "NotAllowedError" && !v.muted) {
      // No user gesture and no autoplay permission: play muted, unblock sound at the first click.
      page.soundBlocked = true;
      log("warning", "sound blocked by the browser's autoplay policy: start it with "
        + "--autoplay-policy=no-user-gesture-required or click the page once");
      v.muted = true;
      await v.play();
    } else if (e.name !== "AbortError") {
      throw e;
    }
  }
}

function stopClip(cmd) {
  const clip = page.clip;
  if (!clip) return Promise.resolve();
  const v = clip.item.el;
  v.pause();
  v.onended = null;
  report("clip_stopped", cmd, performance.now(), { media: clip.item.media, position_s: v.currentTime, paused: true });
  return Promise.resolve();
}

function unmute(cmd, a) {
  const clip = page.clip;
  if (!clip) return Promise.resolve();
  const v = clip.item.el;
  setAudio(v, false, a.pan);
  if (page.soundBlocked) v.muted = true;
  report("clip_unmuted", cmd, performance.now(), { media: clip.item.media, muted: v.muted, pan: a.pan ?? null });
  return Promise.resolve();
}

// --- sound --------------------------------------------------------------------------------------
// pan null: the element's own output (this screen's speakers); a number: a stereo panner on the
// shared output (-1 = left channel, +1 = right channel).
function setAudio(v, muted, pan) {
  if (pan !== null && pan !== undefined) {
    panner(v).pan.value = Number(pan);
  } else if (v._panner) {
    v._panner.pan.value = 0;
  }
  v.muted = muted || page.soundBlocked;
}

function panner(v) {
  if (!page.audio) page.audio = new AudioContext();
  if (page.audio.state === "suspended") page.audio.resume().catch(() => {});
  if (!v._panner) {
    const source = page.audio.createMediaElementSource(v);
    v._panner = page.audio.createStereoPanner();
    source.connect(v._panner).connect(page.audio.destination);
  }
  return v._panner;
}

function unblockSound() {
  if (page.audio && page.audio.state === "suspended") page.audio.resume().catch(() => {});
  if (!page.soundBlocked) return;
  page.soundBlocked = false;
  const clip = page.clip;
  if (clip && !clip.cmd.args.muted) clip.item.el.muted = false;
}
window.addEventListener("pointerdown", unblockSound);
window.addEventListener("keydown", unblockSound);

// --- test pattern (nao-session screens-check) ----------------------------------------------------
function drawPattern() {
  const w = pattern.width = window.innerWidth;
  const h = pattern.height = window.innerHeight;
  const g = pattern.getContext("2d");
  g.fillStyle = "#202020";
  g.fillRect(0, 0, w, h);
  const bars = ["#c0c0c0", "#c0c000", "#00c0c0", "#00c000", "#c000c0", "#c00000", "#0000c0"];
  bars.forEach((c, i) => { g.fillStyle = c; g.fillRect((i * w) / bars.length, 0, w / bars.length + 1, h * 0.45); });
  for (let i = 0; i < 11; i++) {        // grey steps 0 % … 100 %
    const v = Math.round((255 * i) / 10);
    g.fillStyle = `rgb(${v},${v},${v})`;
    g.fillRect((i * w) / 11, h * 0.45, w / 11 + 1, h * 0.15);
  }
  g.strokeStyle = "#ffffff";
  g.lineWidth = Math.max(2, h / 200);
  g.strokeRect(g.lineWidth / 2, g.lineWidth / 2, w - g.lineWidth, h - g.lineWidth);   // the edges must be visible
  g.beginPath();   // a circle must look round: the display's aspect ratio is right
  g.arc(SCREEN === "left" ? w * 0.85 : w * 0.15, h * 0.8, h * 0.12, 0, 2 * Math.PI);
  g.stroke();
  g.fillStyle = "#ffffff";
  g.font = `bold ${Math.round(h / 9)}px sans-serif`;
  g.textAlign = SCREEN === "left" ? "left" : "right";
  g.textBaseline = "middle";
  g.fillText(`${SCREEN.toUpperCase()} screen`, SCREEN === "left" ? w * 0.05 : w * 0.95, h * 0.8);
}

// --- housekeeping -------------------------------------------------------------------------------
async function keepAwake() {
  try { if (navigator.wakeLock) await navigator.wakeLock.request("screen"); } catch (e) { /* optional */ }
}

window.addEventListener("dblclick", () => {
  if (!document.fullscreenElement) document.documentElement.requestFullscreen().catch(() => {});
});

// For tests and the operator's devtools: what this page is doing.
window.screenState = () => {
  const clip = page.clip;
  const v = clip ? clip.item.el : null;
  return {
    screen: SCREEN, connected: !!(page.ws && page.ws.readyState === WebSocket.OPEN),
    shown: [...stage.children].filter((e) => e.classList.contains("on")).map((e) => e.dataset.media),
    pattern: pattern.classList.contains("on"),
    cached: [...page.cache.values()].filter((i) => i.el).map((i) => i.media),
    clip: v ? { media: clip.item.media, paused: v.paused, muted: v.muted, loop: v.loop, ended: v.ended,
                currentTime: v.currentTime, pan: v._panner ? v._panner.pan.value : null } : null,
    audio: page.audio ? page.audio.state : null, brightness: 1 - Number(dim.style.opacity || 0),
    sync_rtt_ms: page.sync.rtt, live: page.live, retired: page.retired, last_command: page.lastCommand,
    videos: [...page.cache.values()].filter((i) => i.kind === "video" && i.el)
      .map((i) => ({ media: i.media, paused: i.el.paused, muted: i.el.muted })),
  };
};

setInterval(ping, 1000);
setInterval(watchdog, 250);
page.watchedAt = performance.now();
connect();

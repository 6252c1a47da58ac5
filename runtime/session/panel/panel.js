// The wizard's / coder's panel: status from the session, one button per input (see
// runtime/session/panels.py for the protocol). It reconnects by itself; it keeps its id in
// sessionStorage so that a reload is the same page (and keeps the control it had).
"use strict";
(() => {
  const panel = location.pathname.replace(/^\//, "");
  const token = new URLSearchParams(location.search).get("token") || "";
  let pageId = sessionStorage.getItem("nao-panel-id");
  if (!pageId) {
    pageId = Math.random().toString(36).slice(2, 12);
    sessionStorage.setItem("nao-panel-id", pageId);
  }
  const $ = (id) => document.getElementById(id);
  let role = "offline";
  let ws = null;
  let ended = false;
  let deadline = null; // performance.now() at which the timeout runs out
  let imitationOpen = false;
  if (panel === "coder") document.body.classList.add("coder");

  function setRole(next) {
    role = next;
    const text = {
      control: panel === "coder" ? "coder" : "controlling wizard page",
      coder: "coder: your taps are logged, they never drive the robot",
      "read-only": "read-only: another wizard page is in control",
      offline: "connection lost — reconnecting…",
      ended: "the session has ended",
    }[next] || next;
    $("role").textContent = text;
    $("role").className = next;
    updateButtons();
  }

  function updateButtons() {
    for (const b of document.querySelectorAll("#buttons button")) {
      const usable = role === "control" || role === "coder";
      b.disabled = !usable || (role === "coder" && b.dataset.action === "imitation" && !imitationOpen);
      if (role === "coder" && b.dataset.action === "imitation") b.hidden = !imitationOpen;
    }
  }

  function makeButtons(buttons) {
    const box = $("buttons");
    box.replaceChildren();
    for (const spec of buttons) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = spec.name;
      b.dataset.action = spec.action;
      if (spec.value !== null && spec.value !== undefined) b.dataset.value = String(spec.value);
      if (spec.help) b.title = spec.help + (spec.key ? ` (key ${spec.key})` : "");
      b.addEventListener("click", () => send(spec));
      box.appendChild(b);
    }
    updateButtons();
  }

  function send(spec) {
    if (!ws || ws.readyState !== WebSocket.OPEN) return;
    const type = role === "coder" ? "tap" : "press";
    ws.send(JSON.stringify({ type, action: spec.action, value: spec.value ?? null }));
  }

  function text(id, value) {
    $(id).textContent = value === null || value === undefined || value === "" ? "—" : String(value);
  }

  function showStatus(s) {
    text("phase", s.phase);
    text("task", s.task ? `${s.task} (${s.screen} screen)` : null);
    text("mode", s.mode);
    const plan = $("plan");
    plan.replaceChildren();
    (s.plan || []).forEach((level, i) => {
      const span = document.createElement("span");
      span.textContent = ` ${level} `;
      if (i + 1 === s.trial) { span.className = "current"; span.setAttribute("aria-current", "step"); }
      plan.appendChild(span);
    });
    if (!(s.plan || []).length) plan.textContent = "—";
    text("trial", s.trial);
    deadline = s.timeout_s === null ? null : performance.now() + s.timeout_s * 1000;
    if (deadline === null) text("timeout", s.acting ? "acting…" : null);
    text("link", s.link);
    text("screens", `L ${s.screens.left}, R ${s.screens.right}`);
    text("says", s.robot_says);
    text("waiting", s.waiting);
    const paused = $("paused");
    paused.hidden = s.paused === null;
    paused.textContent = s.paused === null ? "" : `PAUSED (${s.paused}) — Resume continues`;
    const list = $("messages");
    list.replaceChildren(...s.messages.slice().reverse().map((m) => {
      const li = document.createElement("li"); li.textContent = m; return li;
    }));
    if ("imitation" in s) { imitationOpen = !!s.imitation; updateButtons(); }
  }

  setInterval(() => {
    if (deadline !== null) $("timeout").textContent = `${Math.max(0, (deadline - performance.now()) / 1000).toFixed(1)} s`;
  }, 100);

  function connect() {
    if (ended) return;
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    ws = new WebSocket(`${proto}//${location.host}/ws/${panel}?token=${encodeURIComponent(token)}&page=${pageId}`);
    ws.onmessage = (event) => {
      const m = JSON.parse(event.data);
      if (m.type === "hello") { $("title").textContent = `nao-session ${panel} — ${m.title}`; makeButtons(m.buttons); setRole(m.role); }
      else if (m.type === "status") showStatus(m);
      else if (m.type === "role") setRole(m.role);
      else if (m.type === "end") { ended = true; setRole("ended"); }
      else if (m.type === "echo" && echoes.has(m.n)) { echoes.get(m.n)(performance.now()); echoes.delete(m.n); }
      else if (m.type === "tapped") $("role").textContent = `coder: tap logged (${m.record.attributed})`;
    };
    ws.onclose = () => {
      ws = null;
      if (!ended) { setRole("offline"); setTimeout(connect, 500); }
    };
  }
  window.panelState = () => ({ role, ended, imitationOpen });
  // A bare WebSocket round trip to the session, in ms (benchmarks: the baseline of a tap's latency).
  const echoes = new Map();
  let echoN = 0;
  window.panelEcho = () => new Promise((resolve) => {
    const n = ++echoN;
    const sent = performance.now();
    echoes.set(n, (received) => resolve(received - sent));
    ws.send(JSON.stringify({ type: "echo", n }));
  });
  connect();
})();

// The VOA fleet console: a plain ES module, no build step, nothing fetched from elsewhere.
//
// It reads the fleet's state once over REST (GET /map, /robots, /robots/{id}, /robots/{id}/voa,
// /drone, /decisions, /dispatch, /policy, /audit) and then follows GET /events only: the
// stream is read with fetch() — EventSource cannot send the Authorization header — and parsed
// here; a dropped stream is resumed with Last-Event-ID, and a `resync` event (the server could
// not resume us) means reading the state over REST again.  Every request carries the token
// the user gave (kept in localStorage, or taken from the URL's #token=...).

const TOKEN_KEY = "voa.console.token";
const KINDS = ["relocation", "localization", "approx_localization"];
const TERMINAL = new Set(["completed", "failed", "cancelled"]);
const MAX_DECISIONS = 100;
const MAX_AUDIT = 50;
const COLOURS = ["#d92d20", "#1570ef", "#079455", "#dc6803", "#7a5af8", "#0e9384", "#dd2590", "#4e5ba6"];
const KIND_COLOUR = { relocation: "#1f6feb", localization: "#e36209", approx_localization: "#9a6700" };
const NOW_COLOUR = "#8250df";
const STATUS_COLOUR = {
  proposed: "#98a2b3",
  dispatched: "#84caff",
  en_route: "#1f6feb",
  assisting: "#8250df",
  completed: "#079455",
  failed: "#d92d20",
  cancelled: "#d92d20",
};
const TIMELINE_ROWS = 8;
const DRONE_COLOUR = "#101828";
// The map image's darkest grey (coordinator/api/maps.py DARKEST): the outside is drawn alike.
const DARKEST = 70;

const $ = (selector) => document.querySelector(selector);

const state = {
  session: null, // {token, controller, loading, queue, retryMs, loaded}
  role: null,
  actor: null,
  map: null,
  mapImage: null,
  mapVersion: null,
  robots: new Map(), // id -> {summary, plan, geom, voa, colour, card}
  drones: new Map(), // drone id → its state (GET /drones, then "drone" events)
  decisions: new Map(), // id -> summary
  decisionItems: new Map(), // id -> <li>
  dispatch: null,
  policy: null,
  audit: [],
  lastEventId: null,
  // The newest decision whose record (every robot's candidates then) has been read.
  recordOf: null,
};

// --- the API -------------------------------------------------------------------------------

class ApiError extends Error {
  constructor(method, path, status, detail) {
    super(status ? `${method} ${path}: ${status} ${detail}` : `${method} ${path}: ${detail}`);
    this.method = method;
    this.path = path;
    this.status = status;
    this.detail = detail;
  }
}

// FastAPI's error bodies: {"detail": "text"}, or for 422 a list of {loc, msg}.
async function detailOf(res) {
  let text = "";
  try {
    text = await res.text();
    const body = JSON.parse(text);
    const detail = body && typeof body === "object" ? body.detail : undefined;
    if (typeof detail === "string") return detail;
    if (Array.isArray(detail)) {
      return detail
        .map((e) => {
          const where = (e.loc || []).filter((p) => p !== "body").join(".");
          return where ? `${where}: ${e.msg}` : String(e.msg);
        })
        .join("; ");
    }
    if (detail !== undefined) return JSON.stringify(detail);
  } catch (_) {
    // not JSON: the text itself, below
  }
  return text.trim().slice(0, 300) || res.statusText || "error";
}

async function api(path, { method = "GET", body, session = state.session, cache = "no-store" } = {}) {
  if (!session) throw new ApiError(method, path, 0, "not connected");
  const headers = { Authorization: `Bearer ${session.token}`, Accept: "application/json" };
  const init = { method, headers, signal: session.controller.signal, cache };
  if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch(path, init);
  } catch (e) {
    if (e.name === "AbortError") throw e;
    throw new ApiError(method, path, 0, `the coordinator did not answer (${e.message})`);
  }
  if (!res.ok) {
    const err = new ApiError(method, path, res.status, await detailOf(res));
    if (res.status === 401 && session === state.session) {
      err.handled = true; // tokenRefused says it
      tokenRefused(err);
    }
    throw err;
  }
  if (path.startsWith("/map.png")) return res.blob();
  const type = res.headers.get("content-type") || "";
  return type.includes("json") ? res.json() : res.text();
}

// --- messages in the page ------------------------------------------------------------------

function message(container, cls, text) {
  const box = $(container);
  const div = document.createElement("div");
  div.className = cls;
  const time = document.createElement("span");
  time.className = "muted";
  time.textContent = clock(Date.now() / 1000);
  const body = document.createElement("span");
  body.className = "text";
  body.textContent = text;
  const close = document.createElement("button");
  close.type = "button";
  close.textContent = "×";
  close.title = "dismiss";
  close.addEventListener("click", () => div.remove());
  div.append(time, body, close);
  box.prepend(div);
  while (box.children.length > 5) box.lastElementChild.remove();
  return div;
}

function showError(err) {
  if (!err || err.name === "AbortError" || err.handled) return;
  message("#errors", "error", err instanceof ApiError ? err.message : String(err.message || err));
}

function notice(text) {
  const div = message("#notices", "notice", text);
  setTimeout(() => div.remove(), 6000);
}

// --- the token -----------------------------------------------------------------------------

function storedToken() {
  try {
    return localStorage.getItem(TOKEN_KEY);
  } catch (_) {
    return null;
  }
}

function storeToken(token) {
  try {
    if (token) localStorage.setItem(TOKEN_KEY, token);
    else localStorage.removeItem(TOKEN_KEY);
  } catch (_) {
    // storage disabled: the token lasts as long as the page
  }
}

// "#token=..." in the URL: taken, kept, and removed from the address bar at once.
function fragmentToken() {
  const params = new URLSearchParams(location.hash.replace(/^#/, ""));
  const token = params.get("token");
  if (token !== null) history.replaceState(null, "", location.pathname + location.search);
  return token ? token.trim() : null;
}

function showLogin(show) {
  $("#login").hidden = !show;
  $("#console").hidden = show;
  $("#token-forget").hidden = show;
  if (show) $("#token-input").focus();
}

function tokenRefused(err) {
  stop();
  storeToken(null);
  showLogin(true);
  setStreamState("idle", "not connected");
  message("#errors", "error", `The token was refused (${err.detail}); enter another.`);
}

// --- a session: one token's view of the fleet ----------------------------------------------

function stop() {
  const session = state.session;
  state.session = null;
  if (session) session.controller.abort();
}

function reset() {
  state.role = state.actor = null;
  state.robots.clear();
  state.decisions.clear();
  state.decisionItems.clear();
  state.drones.clear();
  state.dispatch = state.policy = null;
  state.audit = [];
  state.lastEventId = null;
  state.recordOf = null;
  $("#robots").replaceChildren();
  $("#decisions").replaceChildren();
  $("#audit").replaceChildren();
  $("#who").hidden = true;
  document.body.classList.remove("operator");
  delete $("#console").dataset.loaded;
}

async function start(token) {
  stop();
  reset();
  const session = { token, controller: new AbortController(), loading: true, queue: [], retryMs: null };
  state.session = session;
  showLogin(false);
  // The stream is opened first and its events held until the state is read, so nothing
  // that happens while we read is lost (events older than what we read are ignored).
  const opened = openStream(session);
  await Promise.race([opened, sleep(5000)]);
  if (state.session === session) await load(session);
}

function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

async function pages(path, limit = 1000) {
  const items = [];
  for (let offset = 0; ; offset += limit) {
    const sep = path.includes("?") ? "&" : "?";
    const page = await api(`${path}${sep}limit=${limit}&offset=${offset}`);
    items.push(...page.items);
    if (page.items.length === 0 || items.length >= page.total) return items;
  }
}

// At most `width` requests at a time (a large fleet would otherwise open hundreds).
async function eachLimited(values, width, fn) {
  const queue = [...values];
  const worker = async () => {
    while (queue.length) await fn(queue.shift());
  };
  await Promise.all(Array.from({ length: Math.min(width, queue.length) }, worker));
}

async function load(session) {
  session.loading = true;
  session.queue = [];
  const held = (promise, what) =>
    promise.catch((e) => {
      if (e.name !== "AbortError") showError(e);
      return what;
    });
  try {
    const [who, map] = await Promise.all([api("/whoami"), api("/map")]);
    if (state.session !== session) return;
    setWho(who);
    await setMap(map, session);
    const [robots, drone, decisions, dispatch, policy, audit] = await Promise.all([
      pages("/robots"),
      held(api("/drones"), null),
      held(api(`/decisions?limit=${MAX_DECISIONS}`), { items: [], total: 0 }),
      held(api("/dispatch"), null),
      held(api("/policy"), null),
      held(api("/audit?limit=20"), { items: [] }),
    ]);
    if (state.session !== session) return;
    state.robots.clear();
    $("#robots").replaceChildren();
    for (const summary of robots) robotEntry(summary.robot_id).summary = summary;
    await eachLimited(robots.map((r) => r.robot_id), 8, async (id) => {
      try {
        const [full, voa] = await Promise.all([api(`/robots/${id}`), api(`/robots/${id}/voa`)]);
        setPlan(robotEntry(id), full.plan);
        robotEntry(id).voa = voa;
      } catch (e) {
        showError(e); // one robot's plan missing: the others are still shown
      }
    });
    state.drones.clear();
    for (const d of (drone && drone.items) || []) state.drones.set(d.id || "d1", d);
    state.decisions.clear();
    for (const d of decisions.items) state.decisions.set(d.id, summariseDecision(d));
    $("#decisions-total").textContent = `${decisions.total} in all`;
    state.dispatch = dispatch;
    setPolicy(policy);
    state.audit = [...(audit.items || [])].sort((a, b) => (b.seq ?? b.at) - (a.seq ?? a.at));
  } catch (e) {
    showError(e);
  } finally {
    if (state.session === session) {
      session.loading = false;
      const queue = session.queue;
      session.queue = [];
      for (const [type, data] of queue) apply(type, data, session);
      const newest = [...state.decisions.values()].sort((a, b) => b.created_at - a.created_at)[0];
      if (newest) fetchRecord(newest, session);
      renderAll();
      $("#console").dataset.loaded = "true";
    }
  }
}

// --- the event stream ----------------------------------------------------------------------

function setStreamState(key, text) {
  const pill = $("#stream-state");
  pill.dataset.state = key;
  pill.textContent =
    text || { live: "live", reconnecting: "reconnecting…", connecting: "connecting…" }[key] || key;
}

// Keeps reading GET /events while `session` is current; resolves its promise once the first
// connection is up (or has failed), so the state can be read after the stream has started.
function openStream(session) {
  let opened;
  const first = new Promise((resolve) => (opened = resolve));
  (async () => {
    let delay = 1000;
    setStreamState("connecting");
    while (state.session === session) {
      try {
        const headers = { Authorization: `Bearer ${session.token}`, Accept: "text/event-stream" };
        if (state.lastEventId) headers["Last-Event-ID"] = state.lastEventId;
        const res = await fetch("/events", { headers, signal: session.controller.signal, cache: "no-store" });
        if (!res.ok) {
          const err = new ApiError("GET", "/events", res.status, await detailOf(res));
          opened();
          if (res.status === 401) return tokenRefused(err);
          if (res.status === 403) return showError(err);
          throw err;
        }
        setStreamState("live");
        opened();
        delay = 1000;
        await readEvents(res.body, session);
      } catch (e) {
        opened();
        if (state.session !== session || e.name === "AbortError") return;
        setStreamState("reconnecting", `reconnecting… (${e.message})`);
      }
      if (state.session !== session) return;
      setStreamState("reconnecting");
      await sleep(session.retryMs ?? delay);
      delay = Math.min(delay * 2, 15000);
    }
  })();
  return first;
}

// Server-Sent Events parsed as the HTML standard says: lines end in \n, \r\n or \r; a blank
// line ends an event; "field: value" with one optional space; lines starting ":" are comments.
async function readEvents(body, session) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  let event = { type: "", data: [] };
  const line = (text) => {
    if (text === "") {
      if (event.data.length) receive(event.type || "message", event.data.join("\n"), session);
      event = { type: "", data: [] };
      return;
    }
    if (text.startsWith(":")) return;
    const colon = text.indexOf(":");
    const field = colon < 0 ? text : text.slice(0, colon);
    let value = colon < 0 ? "" : text.slice(colon + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "event") event.type = value;
    else if (field === "data") event.data.push(value);
    else if (field === "id" && !value.includes("\0")) state.lastEventId = value;
    else if (field === "retry" && /^\d+$/.test(value)) session.retryMs = Number(value);
  };
  try {
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      if (state.session !== session) return;
      buffer += value;
      let start = 0;
      for (let i = 0; i < buffer.length; i++) {
        const c = buffer[i];
        if (c !== "\n" && c !== "\r") continue;
        if (c === "\r" && i === buffer.length - 1) break; // maybe the first half of \r\n
        line(buffer.slice(start, i));
        if (c === "\r" && buffer[i + 1] === "\n") i++;
        start = i + 1;
      }
      buffer = buffer.slice(start);
    }
  } finally {
    reader.cancel().catch(() => {});
  }
}

function receive(type, text, session) {
  let data;
  try {
    data = JSON.parse(text);
  } catch (e) {
    showError(new Error(`event ${type}: not JSON (${e.message})`));
    return;
  }
  if (type === "hello") {
    // Where this stream starts.  A new stream (or one told to resync) goes on from here; a
    // resumed one keeps its own id until the missed events it is sent move it on.
    session.helloId = data.last_id ?? null;
    if (state.lastEventId === null && session.helloId) state.lastEventId = session.helloId;
    return;
  }
  if (type === "resync") {
    state.lastEventId = session.helloId ?? null;
    notice(`re-reading the fleet's state (${data.reason || "resync"})`);
    load(session);
    return;
  }
  if (session.loading) session.queue.push([type, data]);
  else apply(type, data, session);
}

function apply(type, data, session) {
  switch (type) {
    case "hello":
      break; // handled in receive()
    case "robot":
      onRobot(data, session);
      break;
    case "voa":
      if (data.robot_id) {
        robotEntry(data.robot_id).voa = data;
        dirty.robots.add(data.robot_id);
        schedule();
      }
      break;
    case "decision":
      onDecision(data);
      break;
    case "drone":
      state.drones.set(data.id || "d1", data);
      dirty.map = dirty.drone = true;
      schedule();
      break;
    case "audit":
      onAudit(data, session);
      break;
    default:
      break; // an event this page does not know: newer servers may send more
  }
}

function onRobot(data, session) {
  const summary = data.robot ?? data;
  const id = summary.robot_id;
  if (!id) return;
  const entry = robotEntry(id);
  const old = entry.summary;
  // An event older than what the REST read gave (same plan, older belief) changes nothing.
  const older =
    old && old.belief && summary.belief && old.plan_id === summary.plan_id && summary.belief.seq < old.belief.seq;
  if (!older) entry.summary = { ...(old || {}), ...summary };
  if (summary.plan && typeof summary.plan === "object") setPlan(entry, summary.plan);
  else if (summary.plan_id && (!entry.plan || entry.plan.plan_id !== summary.plan_id)) fetchPlan(id, session);
  dirty.robots.add(id);
  dirty.map = true;
  schedule();
}

async function fetchPlan(id, session) {
  const entry = robotEntry(id);
  if (entry.fetching) return;
  entry.fetching = true;
  try {
    const full = await api(`/robots/${id}`, { session });
    setPlan(entry, full.plan);
    dirty.robots.add(id);
    dirty.map = true;
    schedule();
  } catch (e) {
    showError(e);
  } finally {
    entry.fetching = false;
  }
}

function summariseDecision(d) {
  // A decision event may carry the whole record (every robot considered): keep the summary.
  return {
    id: d.id,
    robot_id: d.robot_id,
    kind: d.kind,
    step: d.step,
    status: d.status,
    created_at: d.created_at,
    updated_at: d.updated_at,
    choice: d.choice || (d.record && d.record.choice) || null,
    requested_by: d.requested_by ?? (d.record && d.record.requested_by) ?? null,
    outcome: d.outcome ?? (d.record && d.record.outcome) ?? null,
    history: d.history || [],
  };
}

function onDecision(data) {
  const d = summariseDecision(data.decision ?? data);
  if (!d.id) return;
  const old = state.decisions.get(d.id);
  if (old && (old.updated_at > d.updated_at || old.history.length > d.history.length)) return;
  state.decisions.set(d.id, d);
  const robot = state.robots.get(d.robot_id);
  if (robot && robot.summary) {
    // The robot's active decision as the decision says (the robot's own event may lag).
    if (!TERMINAL.has(d.status)) robot.summary.active_decision = d.id;
    else if (robot.summary.active_decision === d.id) robot.summary.active_decision = null;
    dirty.robots.add(d.robot_id);
  }
  if (!old) {
    $("#decisions-total").textContent = "";
    if (state.session && !state.session.loading) fetchRecord(d, state.session);
  }
  dirty.decisions = dirty.map = true;
  schedule();
}

// The service scores candidates only while a drone could fly them: while every one is busy each
// robot's live scores are empty.  The charts then show the VOA every robot had when the
// newest decision was taken, from that decision's record (read once per decision).
async function fetchRecord(d, session) {
  if (state.recordOf && state.recordOf.created_at >= d.created_at) return;
  state.recordOf = d;
  try {
    const full = await api(`/decisions/${encodeURIComponent(d.id)}`, { session });
    if (state.recordOf !== d) return;
    for (const [rid, r] of Object.entries((full.record && full.record.robots) || {})) {
      const entry = state.robots.get(rid);
      if (!entry) continue;
      entry.decided = { id: d.id, step: r.current_step, kinds: r.kinds || {} };
      dirty.robots.add(rid);
    }
    schedule();
  } catch (e) {
    showError(e);
  }
}

function onAudit(entry, session) {
  state.audit.unshift(entry);
  state.audit.length = Math.min(state.audit.length, MAX_AUDIT);
  dirty.audit = true;
  // Pausing and the policy have no event of their own: their audit entry says to re-read.
  const action = String(entry.action || "");
  if (action.includes("dispatch")) refresh("/dispatch", (v) => (state.dispatch = v), session);
  if (action.includes("policy")) refresh("/policy", setPolicy, session);
  schedule();
}

async function refresh(path, set, session) {
  try {
    set(await api(path, { session }));
    dirty.controls = true;
    schedule();
  } catch (e) {
    showError(e);
  }
}

// --- state helpers -------------------------------------------------------------------------

function robotEntry(id) {
  let entry = state.robots.get(id);
  if (!entry) {
    entry = { summary: null, plan: null, geom: null, voa: null, colour: null, card: null };
    state.robots.set(id, entry);
    const ids = [...state.robots.keys()].sort();
    ids.forEach((rid, i) => (state.robots.get(rid).colour = COLOURS[i % COLOURS.length]));
    dirty.list = true;
  }
  return entry;
}

function setPlan(entry, plan) {
  entry.plan = plan || null;
  entry.geom = plan ? planGeometry(plan) : null;
}

// The plan's step points as robots/model/motion.py's Plan.from_waypoints cuts them: m =
// round(length / step_length) equal steps along the polyline.
function planGeometry(plan) {
  const w = plan.waypoints;
  const cum = [0];
  for (let i = 1; i < w.length; i++) cum.push(cum[i - 1] + Math.hypot(w[i][0] - w[i - 1][0], w[i][1] - w[i - 1][1]));
  const length = cum[cum.length - 1];
  const m = Math.max(1, Math.round(length / (plan.step_length || 1)));
  const pointAt = (k) => {
    if (k <= 0) return w[0];
    if (k >= m) return w[w.length - 1];
    const arc = (length * k) / m;
    let i = 1;
    while (i < cum.length - 1 && cum[i] < arc) i++;
    const span = cum[i] - cum[i - 1];
    const t = span > 0 ? (arc - cum[i - 1]) / span : 0;
    return [w[i - 1][0] + t * (w[i][0] - w[i - 1][0]), w[i - 1][1] + t * (w[i][1] - w[i - 1][1])];
  };
  return { m, length, pointAt };
}

function setWho(who) {
  state.role = who.role;
  state.actor = who.actor;
  document.body.classList.toggle("operator", who.role === "operator");
  const pill = $("#who");
  pill.hidden = false;
  pill.textContent = `${who.role} (${who.actor})`;
}

async function setMap(map, session) {
  state.map = map;
  $("#map-caption").textContent =
    `${map.spec}: ${map.width} × ${map.height} cells of ${map.resolution} m, version ${map.version}`;
  if (state.mapVersion !== map.version) {
    const blob = await api(map.image, { session, cache: "default" });
    const url = URL.createObjectURL(blob);
    const image = new Image();
    image.src = url;
    await image.decode();
    state.mapImage = image;
    state.mapVersion = map.version;
  }
  dirty.map = true;
}

function setPolicy(policy) {
  state.policy = policy;
  const text = $("#policy-text");
  if (!policy) {
    $("#policy-version").textContent = "";
    return;
  }
  // What PUT /policy takes: every field but the version's own (version, at, actor).
  const { version: _v, at: _a, actor: _b, ...body } = policy;
  if (document.activeElement !== text) text.value = JSON.stringify(body, null, 2);
  const version = policy.version != null ? `version ${policy.version}` : "";
  const by = policy.actor ? ` by ${policy.actor}` : "";
  const at = policy.at ? ` at ${clock(policy.at)}` : "";
  $("#policy-version").textContent = version + by + at;
}

// --- rendering -----------------------------------------------------------------------------

const dirty = { map: false, robots: new Set(), list: false, decisions: false, audit: false, drone: false, controls: false };
let scheduled = false;

function schedule() {
  if (scheduled) return;
  scheduled = true;
  setTimeout(flush, 40); // coalesce a burst of events into one redraw
}

function renderAll() {
  dirty.map = dirty.list = dirty.decisions = dirty.audit = dirty.drone = dirty.controls = true;
  for (const id of state.robots.keys()) dirty.robots.add(id);
  schedule();
}

function flush() {
  scheduled = false;
  if (!state.session) return;
  if (dirty.list) {
    renderRobotList();
    dirty.list = false;
  }
  for (const id of dirty.robots) renderRobot(id);
  dirty.robots.clear();
  if (dirty.decisions) renderDecisions();
  if (dirty.audit) renderAudit();
  if (dirty.drone) renderDrone();
  if (dirty.controls) renderControls();
  if (dirty.map) drawMap();
  dirty.map = dirty.decisions = dirty.audit = dirty.drone = dirty.controls = false;
}

function el(tag, cls, text) {
  const node = document.createElement(tag);
  if (cls) node.className = cls;
  if (text !== undefined) node.textContent = text;
  return node;
}

function clock(unix) {
  return new Date(unix * 1000).toLocaleTimeString([], { hour12: false });
}

function num(v) {
  if (v == null || !Number.isFinite(v)) return "–";
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a >= 1000 || a < 0.001) return v.toExponential(2);
  return v.toPrecision(3);
}

function renderRobotList() {
  const box = $("#robots");
  const ids = [...state.robots.keys()].sort();
  for (const id of ids) {
    const entry = state.robots.get(id);
    if (!entry.card) {
      const card = el("div", "robot");
      card.dataset.robotId = id;
      const head = el("div", "robot-head");
      const chart = document.createElement("canvas");
      chart.setAttribute("aria-label", `VOA of ${id}'s candidates`);
      card.append(head, chart, el("div", "best"));
      entry.card = card;
    }
    box.append(entry.card); // in id order
  }
  $("#robots-total").textContent = `${ids.length} robot${ids.length === 1 ? "" : "s"}`;
  const select = $("#assist-robot");
  const chosen = select.value;
  select.replaceChildren(...ids.map((id) => Object.assign(document.createElement("option"), { value: id, textContent: id })));
  if (ids.includes(chosen)) select.value = chosen;
}

function renderRobot(id) {
  const entry = state.robots.get(id);
  if (!entry) return;
  if (!entry.card) renderRobotList();
  const s = entry.summary || {};
  const card = entry.card;
  card.classList.toggle("offline", s.online === false);
  card.dataset.online = String(s.online !== false);
  const head = card.querySelector(".robot-head");
  const swatch = el("span", "swatch");
  swatch.style.background = entry.colour;
  const m = entry.geom ? entry.geom.m : null;
  const parts = [swatch, el("span", "id", id), el("span", "muted", s.online === false ? "offline" : "online")];
  if (s.step != null) parts.push(el("span", "", `step ${s.step}${m ? ` / ${m}` : ""}`));
  if (s.belief && s.belief.correcting) parts.push(el("span", "muted", "correcting"));
  const active = s.active_decision && state.decisions.get(s.active_decision);
  if (active) parts.push(el("span", "muted", `→ ${active.kind} @ ${active.step} (${active.status})`));
  head.replaceChildren(...parts);
  const shown = shownVoa(entry);
  drawVoa(card.querySelector("canvas"), entry, shown, active);
  const best = [];
  for (const kind of KINDS) {
    const c = shown.get(kind);
    if (!c.length) continue;
    const top = c.reduce((a, b) => (b.voa > a.voa ? b : a));
    best.push(`${kind} best ${num(top.voa)} @ ${top.step}`);
  }
  const where = shown.source === "now" ? "now" : `${shown.source}, from step ${shown.at}`;
  card.querySelector(".best").textContent = best.length
    ? `${where}: ${best.join(" · ")}`
    : "no candidates yet (none ahead, or no VOA computed)";
}

function finite(kinds, kind) {
  const k = kinds && kinds[kind];
  return k && k.candidates ? k.candidates.filter((c) => Number.isFinite(c.voa)) : [];
}

// The candidates a robot's chart shows: its live scores, else those of the newest decision's
// record (`source` says which).
function shownVoa(entry) {
  const live = entry.voa && entry.voa.kinds;
  if (live && KINDS.some((kind) => finite(live, kind).length)) {
    return { source: "now", at: entry.voa.belief ? entry.voa.belief.step : null, get: (k) => finite(live, k) };
  }
  if (entry.decided) {
    const kinds = entry.decided.kinds;
    return { source: `at ${entry.decided.id}`, at: entry.decided.step, get: (k) => finite(kinds, k) };
  }
  return { source: null, at: null, get: () => [] };
}

function sizeCanvas(canvas, cssWidth, cssHeight) {
  const dpr = window.devicePixelRatio || 1;
  const w = Math.max(1, Math.round(cssWidth * dpr));
  const h = Math.max(1, Math.round(cssHeight * dpr));
  if (canvas.width !== w) canvas.width = w;
  if (canvas.height !== h) canvas.height = h;
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, cssWidth, cssHeight);
  return ctx;
}

// One robot's VOA over its candidate steps, every kind, on axes from step 0 to m.
function drawVoa(canvas, entry, shown, active) {
  const W = canvas.clientWidth || 240;
  const H = canvas.clientHeight || 110;
  const ctx = sizeCanvas(canvas, W, H);
  const series = KINDS.map((kind) => [kind, shown.get(kind).slice().sort((a, b) => a.step - b.step)]);
  const all = series.flatMap(([, c]) => c);
  const left = 40, right = 8, top = 8, bottom = 18;
  ctx.font = "10px system-ui, sans-serif";
  ctx.fillStyle = "#667085";
  if (!all.length) {
    ctx.fillText("no candidates", left, H / 2);
    return;
  }
  const steps = all.map((c) => c.step);
  const m = entry.geom ? entry.geom.m : Math.max(...steps);
  // From where the robot is (or the first candidate) to the plan's end: the steps behind it
  // have no candidates.
  const here = entry.summary && entry.summary.step != null ? entry.summary.step : Math.min(...steps);
  const first = Math.max(0, Math.min(here, ...steps) - 1);
  const lo = Math.min(0, ...all.map((c) => c.voa));
  let hi = Math.max(...all.map((c) => c.voa));
  if (!(hi > lo)) hi = lo + 1;
  const X = (step) => left + ((W - left - right) * (step - first)) / Math.max(m - first, 1);
  const Y = (v) => top + ((H - top - bottom) * (hi - v)) / (hi - lo);
  // axes, zero line and labels
  ctx.strokeStyle = "#d0d5dd";
  ctx.lineWidth = 1;
  ctx.beginPath();
  ctx.moveTo(left, top);
  ctx.lineTo(left, H - bottom);
  ctx.lineTo(W - right, H - bottom);
  ctx.stroke();
  if (lo < 0) {
    ctx.setLineDash([2, 2]);
    ctx.beginPath();
    ctx.moveTo(left, Y(0));
    ctx.lineTo(W - right, Y(0));
    ctx.stroke();
    ctx.setLineDash([]);
  }
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  ctx.fillText(num(hi), left - 4, Y(hi));
  ctx.fillText(num(lo), left - 4, Y(lo));
  ctx.textBaseline = "top";
  ctx.textAlign = "left";
  ctx.fillText(`step ${first}`, left, H - bottom + 3);
  ctx.textAlign = "right";
  ctx.fillText(`${m} (end)`, W - right, H - bottom + 3);
  // where the robot is now
  const now = entry.summary && entry.summary.step;
  if (now != null) {
    ctx.strokeStyle = NOW_COLOUR;
    ctx.beginPath();
    ctx.moveTo(X(now), top);
    ctx.lineTo(X(now), H - bottom);
    ctx.stroke();
  }
  for (const [kind, c] of series) {
    if (!c.length) continue;
    ctx.strokeStyle = ctx.fillStyle = KIND_COLOUR[kind];
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    c.forEach((p, i) => (i ? ctx.lineTo(X(p.step), Y(p.voa)) : ctx.moveTo(X(p.step), Y(p.voa))));
    ctx.stroke();
    for (const p of c) {
      ctx.beginPath();
      ctx.arc(X(p.step), Y(p.voa), 2.2, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
  // the decision in force for this robot: a ring on its candidate
  if (active && active.choice && Number.isFinite(active.choice.voa)) {
    ctx.strokeStyle = KIND_COLOUR[active.kind] || "#000";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.arc(X(active.step), Y(Math.max(lo, Math.min(hi, active.choice.voa))), 5, 0, 2 * Math.PI);
    ctx.stroke();
  }
}

function renderDecisions() {
  const list = $("#decisions");
  const items = [...state.decisions.values()].sort((a, b) => b.created_at - a.created_at).slice(0, MAX_DECISIONS);
  const keep = new Set(items.map((d) => d.id));
  // Only the newest are kept: a long-running page must not grow with every decision made.
  for (const id of [...state.decisions.keys()]) if (!keep.has(id)) state.decisions.delete(id);
  for (const [id, li] of state.decisionItems) {
    if (!keep.has(id)) {
      li.remove();
      state.decisionItems.delete(id);
    }
  }
  items.forEach((d, i) => {
    let li = state.decisionItems.get(d.id);
    if (!li) {
      li = decisionItem(d);
      state.decisionItems.set(d.id, li);
    }
    updateDecisionItem(li, d);
    if (list.children[i] !== li) list.insertBefore(li, list.children[i] || null);
  });
  if (!$("#decisions-total").textContent) $("#decisions-total").textContent = `${state.decisions.size} shown`;
  drawTimeline();
}

// The newest decisions on a time axis, one row each: a bar per status, as long as it lasted
// (the last one of an active decision runs to now); an ended decision ends in a tick.
function drawTimeline() {
  const canvas = $("#timeline");
  const items = [...state.decisions.values()].sort((a, b) => b.created_at - a.created_at).slice(0, TIMELINE_ROWS);
  const rowH = 14, left = 46, right = 8, axis = 16;
  const H = items.length ? items.length * rowH + axis + 4 : 0;
  canvas.style.height = `${H}px`;
  if (!items.length) return;
  const W = canvas.clientWidth || 360;
  const ctx = sizeCanvas(canvas, W, H);
  const newest = Math.max(...items.flatMap((d) => d.history.map((h) => h.at)), d0(items));
  const now = Math.max(Date.now() / 1000, newest);
  const oldest = Math.min(...items.map((d) => d.created_at));
  const span = Math.min(900, Math.max(60, (now - oldest) * 1.05));
  const X = (t) => left + ((W - left - right) * (t - (now - span))) / span;
  ctx.font = "10px system-ui, sans-serif";
  ctx.textBaseline = "middle";
  items.forEach((d, row) => {
    const y = 2 + row * rowH;
    ctx.fillStyle = "#344054";
    ctx.textAlign = "right";
    ctx.fillText(d.robot_id, left - 4, y + rowH / 2);
    const h = d.history.length ? d.history : [{ status: d.status, at: d.created_at }];
    h.forEach((step, i) => {
      const end = i + 1 < h.length ? h[i + 1].at : TERMINAL.has(step.status) ? step.at : now;
      const x0 = Math.max(left, X(step.at));
      const x1 = Math.max(x0 + 1, X(end));
      ctx.fillStyle = STATUS_COLOUR[step.status] || "#667085";
      if (TERMINAL.has(step.status)) ctx.fillRect(x0 - 1, y + 1, 3, rowH - 3);
      else ctx.fillRect(x0, y + 3, x1 - x0, rowH - 7);
    });
  });
  // the axis: seconds before now
  const yAxis = 2 + items.length * rowH;
  ctx.strokeStyle = "#d0d5dd";
  ctx.beginPath();
  ctx.moveTo(left, yAxis);
  ctx.lineTo(W - right, yAxis);
  ctx.stroke();
  ctx.fillStyle = "#667085";
  ctx.textBaseline = "top";
  const stepS = [10, 30, 60, 120, 300].find((s) => span / s <= 6) || 300;
  for (let ago = 0; ago <= span; ago += stepS) {
    ctx.textAlign = ago === 0 ? "right" : "center";
    ctx.fillText(ago === 0 ? "now" : `-${ago} s`, X(now - ago), yAxis + 3);
  }
}

function d0(items) {
  return Math.max(...items.map((d) => d.updated_at || d.created_at));
}

function decisionItem(d) {
  const li = el("li", "decision");
  li.dataset.decisionId = d.id;
  const row = el("div", "cancel-row operator-only");
  const reason = el("input", "reason");
  reason.placeholder = "reason for cancelling";
  reason.setAttribute("aria-label", `reason for cancelling ${d.id}`);
  const button = el("button", "cancel", "Cancel");
  button.type = "button";
  button.addEventListener("click", () => cancelDecision(d.id, reason, button));
  row.append(reason, button);
  li.append(el("div", "decision-head"), el("div", "history"), row);
  return li;
}

function updateDecisionItem(li, d) {
  li.dataset.status = d.status;
  const head = li.querySelector(".decision-head");
  const status = el("span", "status", d.status);
  status.dataset.status = d.status;
  const voa = d.choice && Number.isFinite(d.choice.voa) ? ` · VOA ${num(d.choice.voa)}` : "";
  head.replaceChildren(
    el("span", "", clock(d.created_at)),
    el("strong", "", d.robot_id),
    el("span", "", `${d.kind} @ step ${d.step}${voa}`),
    status,
    el("span", "id", d.id),
  );
  const t0 = d.history.length ? d.history[0].at : d.created_at;
  const steps = d.history.map((h, i) => {
    const when = i === 0 ? clock(h.at) : `+${(h.at - t0).toFixed(1)} s`;
    const who = h.by ? ` by ${h.by}` : "";
    const why = h.reason ? ` (${h.reason})` : "";
    return el("span", "step", `${h.status} ${when}${who}${why}`);
  });
  const history = li.querySelector(".history");
  history.replaceChildren();
  steps.forEach((s, i) => {
    if (i) history.append(" → ");
    history.append(s);
  });
  if (d.requested_by) history.append(` · requested by ${d.requested_by}`);
  li.querySelector(".cancel-row").hidden = TERMINAL.has(d.status);
}

async function cancelDecision(id, reasonInput, button) {
  button.disabled = true;
  try {
    const d = await api(`/decisions/${encodeURIComponent(id)}/cancel`, {
      method: "POST",
      body: { reason: reasonInput.value.trim() },
    });
    if (d && d.id) onDecision(d);
    reasonInput.value = "";
    notice(`decision ${id} cancelled`);
  } catch (e) {
    showError(e);
  } finally {
    button.disabled = false;
  }
}

function renderAudit() {
  const list = $("#audit");
  list.replaceChildren(
    ...state.audit.map((a) => {
      const detail = a.detail && typeof a.detail === "object" ? JSON.stringify(a.detail) : a.detail || "";
      return el("li", "", `${clock(a.at)} ${a.actor} ${a.action} ${a.target || ""} ${detail}`.trim());
    }),
  );
}

function renderDrone() {
  const info = $("#drone-info");
  if (!state.drones.size) {
    info.textContent = "drone: none attached";
    return;
  }
  info.textContent = [...state.drones.values()].map(droneLine).join("\n");
}

function droneLine(d) {
  const name = `drone ${d.id || "d1"}`;
  if (!d.link) return `${name}: no link${d.link_error ? ` (${d.link_error})` : ""}`;
  const p = d.position;
  const where = p ? `at (${p.x.toFixed(1)}, ${p.y.toFixed(1)}) m, ${p.alt.toFixed(1)} m up` : "position unknown";
  const battery = d.battery_pct != null ? `, battery ${Math.round(d.battery_pct)}%` : "";
  const charging = d.charging ? ", charging" : "";
  const job = d.job ? `; job ${d.job.decision_id}: ${d.job.kind} of ${d.job.robot_id} at step ${d.job.step} (${d.job.phase})` : "; idle";
  return `${name}: ${d.mode || "?"}${d.armed ? ", armed" : ""}, ${where}${battery}${charging}${job}`;
}

function renderControls() {
  const paused = state.dispatch ? state.dispatch.paused : null;
  $("#dispatch-state").textContent = paused == null ? "?" : paused ? "paused" : "running";
  $("#dispatch-pause").disabled = paused === true;
  $("#dispatch-resume").disabled = paused === false;
}

// --- the map -------------------------------------------------------------------------------

let mapWidth = 0;

function shadeOf(cost) {
  const [lo, hi] = state.map.cost_range;
  const t = Math.min(1, Math.max(0, (cost - lo) / (hi - lo)));
  const g = Math.round(255 - t * (255 - DARKEST));
  return `rgb(${g},${g},${g})`;
}

function drawMap() {
  const map = state.map;
  const canvas = $("#map");
  if (!map) return;
  const [x0, y0, x1, y1] = map.extent;
  const W = canvas.parentElement.clientWidth || 600;
  mapWidth = W;
  const H = Math.min(W * ((y1 - y0) / (x1 - x0)), Math.max(320, window.innerHeight * 0.8));
  canvas.style.height = `${H}px`;
  const ctx = sizeCanvas(canvas, W, H);
  const pad = 6;
  const scale = Math.min((W - 2 * pad) / (x1 - x0), (H - 2 * pad) / (y1 - y0));
  const offX = (W - scale * (x1 - x0)) / 2;
  const offY = (H - scale * (y1 - y0)) / 2;
  const X = (x) => offX + (x - x0) * scale;
  const Y = (y) => offY + (y1 - y) * scale;
  ctx.fillStyle = shadeOf(map.outside_cost);
  ctx.fillRect(0, 0, W, H);
  if (state.mapImage) {
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(state.mapImage, X(x0), Y(y1), (x1 - x0) * scale, (y1 - y0) * scale);
  }
  const ids = [...state.robots.keys()].sort();
  // plans first, so every belief and label is drawn over every path
  for (const id of ids) {
    const r = state.robots.get(id);
    if (!r.plan) continue;
    const w = r.plan.waypoints;
    ctx.strokeStyle = r.colour;
    ctx.globalAlpha = r.summary && r.summary.online === false ? 0.35 : 0.85;
    ctx.lineWidth = 2;
    ctx.beginPath();
    w.forEach(([x, y], i) => (i ? ctx.lineTo(X(x), Y(y)) : ctx.moveTo(X(x), Y(y))));
    ctx.stroke();
    ctx.fillStyle = r.colour;
    const [gx, gy] = w[w.length - 1];
    ctx.fillRect(X(gx) - 4, Y(gy) - 4, 8, 8); // the goal
    ctx.globalAlpha = 1;
  }
  for (const id of ids) {
    const r = state.robots.get(id);
    const s = r.summary;
    // the intercept of the robot's active decision (the plan's point at its step)
    const d = s && s.active_decision && state.decisions.get(s.active_decision);
    if (d && r.geom) {
      const [tx, ty] = r.geom.pointAt(d.step);
      ctx.strokeStyle = KIND_COLOUR[d.kind] || r.colour;
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.arc(X(tx), Y(ty), 7, 0, 2 * Math.PI);
      ctx.stroke();
    }
    if (!s || !s.belief) continue;
    const [mx, my] = s.belief.mean;
    const e = ellipse(s.belief.cov);
    ctx.fillStyle = r.colour;
    ctx.strokeStyle = r.colour;
    ctx.globalAlpha = 0.18;
    ctx.beginPath();
    ctx.ellipse(X(mx), Y(my), Math.max(1.5, e.rx * scale), Math.max(1.5, e.ry * scale), -e.angle, 0, 2 * Math.PI);
    ctx.fill();
    ctx.globalAlpha = 1;
    ctx.lineWidth = 1.5;
    ctx.stroke();
    ctx.beginPath();
    ctx.arc(X(mx), Y(my), 3.5, 0, 2 * Math.PI);
    ctx.fill();
    label(ctx, id, X(mx) + 6, Y(my) - 6, r.colour);
  }
  drawDrones(ctx, X, Y);
  scaleBar(ctx, scale, H);
}

// The 2-sigma ellipse of a 2×2 covariance: semi-axes 2·sqrt(eigenvalues), the major axis at
// `angle` (rad, counter-clockwise from +x in the map; the canvas's y points down, hence -angle).
function ellipse(cov) {
  const a = cov[0][0];
  const b = 0.5 * (cov[0][1] + cov[1][0]);
  const c = cov[1][1];
  const mid = 0.5 * (a + c);
  const r = Math.hypot(0.5 * (a - c), b);
  return {
    rx: 2 * Math.sqrt(Math.max(mid + r, 0)),
    ry: 2 * Math.sqrt(Math.max(mid - r, 0)),
    angle: 0.5 * Math.atan2(2 * b, a - c),
  };
}

function label(ctx, text, x, y, colour) {
  ctx.font = "bold 12px system-ui, sans-serif";
  ctx.textAlign = "left";
  ctx.textBaseline = "alphabetic";
  ctx.lineWidth = 3;
  ctx.strokeStyle = "rgba(255,255,255,0.9)";
  ctx.strokeText(text, x, y);
  ctx.fillStyle = colour;
  ctx.fillText(text, x, y);
}

function drawDrones(ctx, X, Y) {
  for (const d of state.drones.values()) drawDrone(ctx, X, Y, d);
}

function drawDrone(ctx, X, Y, d) {
  if (!d.position) return;
  const px = X(d.position.x);
  const py = Y(d.position.y);
  const job = d.job;
  const robot = job && state.robots.get(job.robot_id);
  if (robot && robot.geom) {
    // its flight: a dashed line to the intercept point p_l of the job's robot
    const [tx, ty] = robot.geom.pointAt(job.step);
    ctx.strokeStyle = DRONE_COLOUR;
    ctx.lineWidth = 1.5;
    ctx.setLineDash([6, 4]);
    ctx.beginPath();
    ctx.moveTo(px, py);
    ctx.lineTo(X(tx), Y(ty));
    ctx.stroke();
    ctx.setLineDash([]);
    ctx.beginPath();
    ctx.moveTo(X(tx) - 5, Y(ty) - 5);
    ctx.lineTo(X(tx) + 5, Y(ty) + 5);
    ctx.moveTo(X(tx) + 5, Y(ty) - 5);
    ctx.lineTo(X(tx) - 5, Y(ty) + 5);
    ctx.stroke();
  }
  ctx.fillStyle = DRONE_COLOUR;
  ctx.beginPath();
  ctx.moveTo(px, py - 8);
  ctx.lineTo(px + 7, py);
  ctx.lineTo(px, py + 8);
  ctx.lineTo(px - 7, py);
  ctx.closePath();
  ctx.fill();
  const battery = d.battery_pct != null ? ` ${Math.round(d.battery_pct)}%` : "";
  label(ctx, `${d.id || "drone"}${battery}`, px + 9, py + 4, DRONE_COLOUR);
}

function scaleBar(ctx, scale, H) {
  const target = 80 / scale; // metres in about 80 px
  const exp = 10 ** Math.floor(Math.log10(target));
  const metres = [1, 2, 5, 10].map((f) => f * exp).filter((v) => v <= target).pop() || exp;
  const x = 12;
  const y = H - 14;
  ctx.strokeStyle = "#101828";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(x, y - 4);
  ctx.lineTo(x, y);
  ctx.lineTo(x + metres * scale, y);
  ctx.lineTo(x + metres * scale, y - 4);
  ctx.stroke();
  label(ctx, `${metres} m`, x + 4, y - 6, "#101828");
}

function mapLegend() {
  const legend = $("#map-legend");
  legend.replaceChildren(
    el("span", "", "white: free · dark: costly · line: plan · ■ goal · filled ellipse: belief 2σ · ○ active decision's intercept · ◆ drone, dashed: its flight"),
  );
}

// --- operator controls ---------------------------------------------------------------------

async function act(button, path, body, done) {
  button.disabled = true;
  try {
    const answer = await api(path, { method: "POST", body });
    notice(done(answer));
    return answer;
  } catch (e) {
    showError(e);
    return null;
  } finally {
    button.disabled = false;
    renderControls();
  }
}

function wire() {
  $("#token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const token = $("#token-input").value.trim();
    if (!token) {
      showError(new Error("enter a token first"));
      return;
    }
    $("#token-input").value = "";
    storeToken(token);
    start(token);
  });
  $("#token-forget").addEventListener("click", () => {
    storeToken(null);
    stop();
    reset();
    showLogin(true);
    setStreamState("idle", "not connected");
  });
  $("#dispatch-pause").addEventListener("click", async (ev) => {
    const answer = await act(ev.currentTarget, "/dispatch/pause", {}, () => "dispatch paused");
    if (answer && typeof answer === "object" && "paused" in answer) state.dispatch = answer;
    renderControls();
  });
  $("#dispatch-resume").addEventListener("click", async (ev) => {
    const answer = await act(ev.currentTarget, "/dispatch/resume", {}, () => "dispatch resumed");
    if (answer && typeof answer === "object" && "paused" in answer) state.dispatch = answer;
    renderControls();
  });
  $("#drone-rtl").addEventListener("click", (ev) => act(ev.currentTarget, "/drones/rtl", {}, () => "every drone told to return to launch"));
  $("#assist-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const robot = $("#assist-robot").value;
    if (!robot) return showError(new Error("no robot to assist"));
    const body = { kind: $("#assist-kind").value };
    const step = $("#assist-step").value.trim();
    if (step) body.step = Number(step);
    act($("#assist-submit"), `/robots/${encodeURIComponent(robot)}/assist`, body, (d) =>
      d && d.id ? `assistance requested: decision ${d.id} (${d.kind} @ ${d.step})` : `assistance requested for ${robot}`,
    ).then((d) => d && d.id && onDecision(d));
  });
  $("#policy-reload").addEventListener("click", () => refresh("/policy", setPolicy, state.session));
  $("#policy-save").addEventListener("click", async (ev) => {
    let body;
    try {
      body = JSON.parse($("#policy-text").value);
    } catch (e) {
      showError(new Error(`the policy is not JSON: ${e.message}`));
      return;
    }
    const button = ev.currentTarget;
    button.disabled = true;
    try {
      const saved = await api("/policy", { method: "PUT", body });
      $("#policy-text").blur();
      setPolicy(saved);
      notice(`policy saved${saved && saved.version != null ? ` (version ${saved.version})` : ""}`);
    } catch (e) {
      showError(e);
    } finally {
      button.disabled = false;
    }
  });
  new ResizeObserver(() => {
    const width = $("#map-box").clientWidth;
    if (width !== mapWidth && state.map) {
      dirty.map = true;
      for (const id of state.robots.keys()) dirty.robots.add(id);
      schedule();
    }
  }).observe($("#map-box"));
  mapLegend();
  $("#timeline-legend").replaceChildren(
    ...Object.entries(STATUS_COLOUR).flatMap(([status, colour]) => {
      const key = el("span", "key");
      key.style.background = colour;
      return [key, el("span", "", status)];
    }),
  );
}

function main() {
  wire();
  // The timeline's "now" moves on without events: redrawn every 2 s (no request is made).
  setInterval(() => {
    if (state.session && state.decisions.size) drawTimeline();
  }, 2000);
  const token = fragmentToken() || storedToken();
  if (token) {
    storeToken(token);
    start(token);
  } else {
    showLogin(true);
  }
}

main();

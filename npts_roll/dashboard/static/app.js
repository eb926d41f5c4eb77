// npts-roll dashboard page: a Foxglove WebSocket client of the dashboard's JSON channels.
//
// Protocol (foxglove.websocket.v1 or foxglove.sdk.v1, the Foxglove WebSocket protocol, https://github.com/foxglove/ws-protocol
// docs/spec.md): the server sends text frames "serverInfo" and "advertise" ({channels: [{id, topic,
// encoding, schemaName, schema}]}); the client sends {op: "subscribe", subscriptions: [{id,
// channelId}]}; data comes as binary frames, opcode 0x01 "Message Data": u8 opcode, u32 LE
// subscription id, u64 LE log time [ns], then the payload (here UTF-8 JSON).
"use strict";

const STRIP_S = 20;              // strip chart span [s]
const REDRAW_MS = 200;           // charts redrawn at most 5 times a second (a tablet's CPU)
const RECONNECT_MS = 2000;
// The server sends dashboard/status at least once a second: this long without any message, the
// link is taken as dead (a network that drops without closing the TCP connection, a tab that slept)
// and the page reconnects on its own rather than wait for the browser to notice.
const LINK_STALE_MS = 4000;
const CONNECT_TIMEOUT_MS = 5000;  // a connection attempt that does not open in this long is retried
const CHECK_MS = 500;             // how often the page checks that what it shows is live

const dash = {                   // debug and test view of the page's state
  connected: false, openedMs: 0, statusMs: 0, live: false, notLive: "connecting", lastMessageMs: 0, lastLiveMs: 0, reconnects: 0,
  serverInfo: null, advertised: [], subscribed: {}, messages: {},
  points: { strip: 0, psd: 0 }, stripSpan_s: 0, metrics: null, status: null, serverStatus: [], errors: [],
};
window.__dashboard = dash;

const $ = (id) => document.getElementById(id);
// Units spelt one way on the page, as printed: m/s², m/s¹·⁷⁵, (m/s²)²/Hz. The JSON and the node's
// texts write m/s^2 and m/s^1.75 (ASCII); everything shown goes through this.
const SUPERSCRIPT = { "0": "⁰", "1": "¹", "2": "²", "3": "³", "4": "⁴", "5": "⁵", "6": "⁶", "7": "⁷", "8": "⁸", "9": "⁹",
                      ".": "·", "-": "⁻" };
const units = (text) => String(text).replace(/\^(-?[0-9]+(?:\.[0-9]+)?)/g,
  (_, power) => [...power].map((c) => SUPERSCRIPT[c]).join(""));
window.__units = units;
// No raw true/false on the page.
const yesNo = (text) => text === "true" ? "yes" : text === "false" ? "no" : (text || "–");
// Seconds as a person reads a duration.
const duration = (s) => s === null || s === undefined || !isFinite(s) ? "–" : s < 120 ? `${s.toFixed(0)} s`
  : s < 7200 ? `${(s / 60).toFixed(1)} min` : `${(s / 3600).toFixed(2)} h`;
// The tablet's own clock, 24 h.
const clock = (ms) => { const d = new Date(ms); return [d.getHours(), d.getMinutes(), d.getSeconds()].map((v) => String(v).padStart(2, "0")).join(":"); };
const fmt = (v, digits = 3) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toPrecision(digits);

// --- charts ---------------------------------------------------------------------------------------

const COLORS = { patient: "#ff8a3d", npts: "#4da3ff", floor_vertical: "#a0a8b0", npts_vertical: "#4da3ff",
                 patient_vertical: "#ff8a3d", npts_roll: "#52c77a" };
const AXIS = { stroke: "#c7d0da", grid: { stroke: "#2c3846", width: 1 }, ticks: { stroke: "#2c3846" } };
// Log-axis tick labels: 0.01 .. 100 as they are, the rest as powers of ten (1e-5), never a rounded "0".
const LOG_TICKS = (u, vals) => vals.map((v) => v === null ? "" : (v >= 0.01 && v <= 1000 ? String(+v.toPrecision(2)) : v.toExponential(0)));
const strip = { patient: { t: [], z: [] }, npts: { t: [], z: [] } };
const psd = {};                  // key -> latest dashboard/psd message
let stripPlot = null, psdPlot = null, dirty = false;

function chartSize(el) {
  const w = Math.max(280, el.clientWidth);
  return { width: w, height: Math.max(240, Math.min(420, Math.round(w * 0.38))) };
}

function makeCharts() {
  const stripEl = $("strip"), psdEl = $("psd");
  stripPlot = new uPlot({
    ...chartSize(stripEl),
    scales: { x: { time: false, range: [-STRIP_S, 0] }, y: { auto: true } },
    legend: { live: false },
    series: [
      { label: "time [s]" },
      { label: "patient (m/s²)", stroke: COLORS.patient, width: 1.5, spanGaps: true },
      { label: "NPTS (m/s²)", stroke: COLORS.npts, width: 1.5, spanGaps: true },
    ],
    axes: [{ ...AXIS, label: "time [s] (0 = the latest sample)" }, { ...AXIS, label: "vertical acceleration [m/s²]", size: 70 }],
  }, [[], [], []], stripEl);
  psdPlot = new uPlot({
    ...chartSize(psdEl),
    // The frequency axis ends where the spectra's content does (the server's axis_max_hz: at least
    // 80 Hz, never past Nyquist), not at the next decade above Nyquist as a log scale would.
    scales: { x: { time: false, distr: 3, range: (u, lo, hi) => psdRange(lo, hi) }, y: { distr: 3 }, r: { distr: 3 } },
    legend: { live: false },
    series: [
      { label: "f [Hz]" },
      { label: "floor vertical", stroke: COLORS.floor_vertical, width: 1.5, spanGaps: true, scale: "y" },
      { label: "NPTS vertical", stroke: COLORS.npts_vertical, width: 2, spanGaps: true, scale: "y" },
      { label: "patient vertical", stroke: COLORS.patient_vertical, width: 2, spanGaps: true, scale: "y" },
      { label: "NPTS roll (right axis)", stroke: COLORS.npts_roll, width: 1.5, dash: [6, 4], spanGaps: true, scale: "r" },
    ],
    axes: [
      { ...AXIS, label: "frequency [Hz]", values: LOG_TICKS },
      { ...AXIS, scale: "y", label: "PSD [(m/s²)²/Hz]", size: 80, values: LOG_TICKS },
      { ...AXIS, scale: "r", side: 1, label: "roll PSD [(rad/s²)²/Hz]", size: 80, grid: { show: false }, values: LOG_TICKS },
    ],
  }, [[1, 2], [null, null], [null, null], [null, null], [null, null]], psdEl);
  window.addEventListener("resize", () => {
    stripPlot.setSize(chartSize(stripEl));
    psdPlot.setSize(chartSize(psdEl));
  });
}

function psdRange(lo, hi) {
  const have = Object.values(psd);
  const top = have.length ? Math.max(...have.map((m) => m.axis_max_hz || 0)) : 0;
  const low = have.length ? Math.min(...have.map((m) => m.df_hz || Infinity)) : lo;
  const range = top > 0 && isFinite(low) ? [low, top] : [lo, hi];
  dash.psdRange = range;
  return range;
}

function positive(f, p, limit) {   // a log axis has no room for 0 Hz or a zero PSD
  const xs = [], ys = [];
  for (let i = 0; i < f.length; i++) {
    if (f[i] > 0 && (!limit || f[i] <= limit)) { xs.push(f[i]); ys.push(p[i] !== null && p[i] > 0 ? p[i] : null); }
  }
  return [xs, ys];
}

function redraw() {
  if (!dirty) return;
  dirty = false;
  const bodies = ["patient", "npts"].filter((b) => strip[b].t.length);
  if (bodies.length) {
    // Seconds before the newest sample: the right edge is now, whatever the stamps' epoch.
    const newest = Math.max(...bodies.map((b) => strip[b].t[strip[b].t.length - 1]));
    const tables = ["patient", "npts"].map((b) => strip[b].t.length ? [strip[b].t.map((t) => t - newest), strip[b].z]
                                                                      : [[-STRIP_S], [null]]);
    stripPlot.setData(uPlot.join(tables));
    dash.points.strip = strip.patient.t.length + strip.npts.t.length;
    dash.stripSpan_s = Math.max(...bodies.map((b) => newest - strip[b].t[0]));
  }
  const keys = ["floor_vertical", "npts_vertical", "patient_vertical", "npts_roll"];
  const have = keys.filter((k) => psd[k]);
  if (have.length) {
    const limit = Math.max(...have.map((k) => psd[k].axis_max_hz || 0)) || null;
    const tables = keys.map((k) => psd[k] ? positive(psd[k].frequency_hz, psd[k].psd, limit) : [[], []]);
    const present = tables.filter((t) => t[0].length);
    if (present.length) {
      const joined = uPlot.join(present);
      const cols = [joined[0]];
      let j = 1;
      for (const t of tables) cols.push(t[0].length ? joined[j++] : joined[0].map(() => null));
      psdPlot.setData(cols);
      dash.points.psd = present.reduce((n, t) => n + t[0].length, 0);
    }
  }
}
setInterval(redraw, REDRAW_MS);

// --- messages -------------------------------------------------------------------------------------

function onAccel(m) {
  for (const body of ["patient", "npts"]) {
    const s = strip[body], add = m[body];
    if (!add || !add.t_s.length) continue;
    if (s.t.length && add.t_s[0] < s.t[s.t.length - 1] - 1) { s.t = []; s.z = []; }   // a restart, a looped bag
    for (let i = 0; i < add.t_s.length; i++) { s.t.push(add.t_s[i]); s.z.push(add.z_m_s2[i]); }
  }
  const newest = Math.max(...["patient", "npts"].map((b) => strip[b].t.length ? strip[b].t[strip[b].t.length - 1] : -Infinity));
  for (const body of ["patient", "npts"]) {
    const s = strip[body];
    let cut = 0;
    while (cut < s.t.length && s.t[cut] < newest - STRIP_S) cut++;
    if (cut) { s.t.splice(0, cut); s.z.splice(0, cut); }
  }
  dirty = true;
}

function onPsd(m) {
  psd[m.key] = m;
  const peaks = ["floor_vertical", "npts_vertical", "patient_vertical", "npts_roll"]
    .filter((k) => psd[k]).map((k) => `${k.replace("_", " ")} ${fmt(psd[k].peak_hz)} Hz [${units(psd[k].units)}]`);
  $("psd-peaks").textContent = "peaks: " + peaks.join(" · ") + (m.df_hz ? ` · bin ${fmt(m.df_hz)} Hz` : "");
  dirty = true;
}

const COMFORT = ["not uncomfortable", "a little uncomfortable", "fairly uncomfortable", "uncomfortable",
                 "very uncomfortable", "extremely uncomfortable"];
const COMFORT_RANGES = ["< 0.315", "0.315–0.63", "0.5–1", "0.8–1.6", "1.25–2.5", "> 2"];

function onMetrics(m) {
  dash.metrics = m;
  const v = m.vertical || {};
  $("m-a_w").textContent = fmt(v.a_w_rms_m_s2);
  const th = (config && config.thresholds) || {};
  $("m-a_w").parentElement.classList.toggle("over", th.a_w_m_s2 != null && v.a_w_rms_m_s2 > th.a_w_m_s2);
  $("m-vdv").parentElement.classList.toggle("over", th.vdv_m_s175 != null && v.vdv_m_s175 > th.vdv_m_s175);
  $("m-running_rms").textContent = fmt(v.running_rms_exp_m_s2);
  $("m-mtvv").textContent = fmt(v.mtvv_exp_m_s2);
  $("m-vdv").textContent = fmt(v.vdv_m_s175);
  // The band the unknown mattress leaves (vibration/patient band.*), beside each value.
  const band = m.band || {};
  const range = (r) => (r && r[0] !== null && r[1] !== null ? `band ${fmt(r[0])}–${fmt(r[1])}` : "");
  $("m-a_w-band").textContent = range(band.a_w_rms_m_s2);
  $("m-vdv-band").textContent = range(band.vdv_m_s175);
  $("m-crest").textContent = fmt(v.crest_factor);
  $("m-duration").textContent = v.duration_s === null || v.duration_s === undefined ? "–" : v.duration_s.toFixed(0);
  const zone = $("m-zone");
  // "too_short": under ISO 2631-1's least duration there is no verdict yet, and the values are provisional.
  zone.textContent = v.health_zone ? v.health_zone.replace("_", " ") + (v.provisional ? " (provisional)" : "") : "–";
  if (band.health_zone && band.health_zone.startsWith("between")) zone.textContent += ` · band: ${band.health_zone}`;
  zone.className = "zone zone-" + (v.health_zone || "none");
  const exposure_s = v.exposure_duration_s || 0;
  const over = exposure_s < 120 ? `${exposure_s.toFixed(0)} s` : exposure_s < 7200 ? `${(exposure_s / 60).toFixed(1)} min`
                                                                                    : `${(exposure_s / 3600).toFixed(1)} h`;
  $("m-hgcz").textContent = `caution zone ${fmt(v.hgcz_lower_m_s2)}–${fmt(v.hgcz_upper_m_s2)} m/s² for ` +
    `${over} of exposure (${v.health_method || "–"} method)` +
    (v.band_limit_hz !== null && v.band_limit_hz < 80 ? ` · band-limited to ${fmt(v.band_limit_hz)} Hz` : "");
  $("m-total").textContent = fmt(m.total_a_w_m_s2);
  const on = (m.comfort || "").split(" to ");
  $("comfort-scale").replaceChildren(...COMFORT.map((name, i) => {
    const li = document.createElement("li");
    li.textContent = `${name} (${COMFORT_RANGES[i]})`;
    if (on.includes(name)) li.className = "on";
    return li;
  }));
  const l = m.lateral || {};
  $("m-lateral").textContent = `lateral (Wd): a_w ${fmt(l.a_w_rms_m_s2)} m/s² · MTVV ${fmt(l.mtvv_exp_m_s2)} m/s² · ` +
    `VDV ${fmt(l.vdv_m_s175)} m/s¹·⁷⁵ · zone ${(l.health_zone || "–").replace("_", " ")}`;
}

const EU_ZONE_TEXT = { below_action: "below the action value", above_action: "above the action value",
                       above_limit: "above the limit value", too_short: "too short (provisional)" };
const EU_ZONE_CLASS = { below_action: "below", above_action: "caution", above_limit: "above", too_short: "too_short" };

function onTrip(t) {
  dash.trip = t;
  const eu = t.eu_values || {};
  $("t-a8").textContent = fmt(t.a8_m_s2);
  $("t-vdv").textContent = fmt(t.vdv_m_s175);
  $("t-a8-tile").classList.toggle("over", eu.a8_m_s2 && t.a8_m_s2 > eu.a8_m_s2.action);
  $("t-vdv-tile").classList.toggle("over", eu.vdv_m_s175 && t.vdv_m_s175 > eu.vdv_m_s175.action);
  const above = t.time_above_action_s;
  $("t-above").textContent = above === null || above === undefined ? "–" : above < 120 ? above.toFixed(0) : above < 7200 ? (above / 60).toFixed(1) : (above / 3600).toFixed(2);
  $("t-above-unit").textContent = above === null || above === undefined || above < 120 ? "s" : above < 7200 ? "min" : "h";
  $("t-total").textContent = fmt(t.total_value_m_s2);
  const euZone = $("t-eu");
  euZone.textContent = t.eu_zone ? EU_ZONE_TEXT[t.eu_zone] || t.eu_zone : "–";
  euZone.className = "zone zone-" + (EU_ZONE_CLASS[t.eu_zone] || "none");
  const health = $("t-health");
  health.textContent = t.health_zone && t.health_zone !== "none"
    ? t.health_zone.replace("_", " ") + (t.health_zone === "too_short" ? " (provisional)" : "") : "–";
  health.className = "zone zone-" + (t.health_zone || "none");
  const state = { open: "in progress", ended: "ended", none: "no trip yet" }[t.state] || "–";
  $("t-id").textContent = t.trip_id ? `${t.trip_id} · ${state}` : state;
  $("t-time").textContent = `measured ${duration(t.measured_s)} of ${duration(t.wall_s)} wall time` +
    (t.gap_s ? ` (gaps ${duration(t.gap_s)}, not counted)` : "") +
    ` · ${t.sessions ?? "–"} session${t.sessions === 1 ? "" : "s"} of the node` +
    (t.start_utc ? ` · started ${t.start_utc}` : "");
  showTripEnd(t);
  showWeight(t);
  const banner = $("trip-banner");
  banner.hidden = !t.not_recorded;
  banner.className = "banner" + (t.journal === "failing" ? " alert" : "");
  $("trip-banner-title").textContent = t.not_recorded ? `Trip not recorded: ${t.not_recorded}` : "";
}

// Ending the trip: the button when the dashboard allows it (--allow-trip-end), else the command.
let tripEndAnswer = "", tripEndOf = null;
function showTripEnd(t) {
  if (t.trip_id !== tripEndOf && t.state === "open") tripEndAnswer = "";  // the next patient's trip
  if (t.state === "open") tripEndOf = t.trip_id;
  const end = (config && config.trip_end) || { service: "trip/end", type: "std_srvs/srv/Trigger", button: false };
  const button = $("t-end");
  button.hidden = !end.button;
  button.disabled = !end.button || t.state !== "open";
  const how = end.button ? "The button ends it: the next sample starts a new trip; nothing recorded is deleted."
    : `To end this trip and start the next, on the vehicle's computer: ${end.command || "npts-roll end-trip"} ` +
      `(or ros2 service call ${end.service} ${end.type}); the dashboard was started without --allow-trip-end.`;
  $("t-reset").textContent = tripEndAnswer ? `${tripEndAnswer} · ${how}` : how;
}

async function endTrip() {
  const end = config && config.trip_end;
  if (!end || !end.button) return;
  if (!window.confirm("End this trip? Its totals are kept in the record; the next sample starts a new trip.")) return;
  const button = $("t-end");
  button.disabled = true;
  try {
    const response = await fetch(end.path, { method: "POST", headers: end.header, cache: "no-store" });
    const text = await response.text();
    let answer;
    try { answer = JSON.parse(text); } catch (e) { answer = { message: text.trim() }; }
    tripEndAnswer = (response.ok && answer.success ? "Ended: " : "Not ended: ") + (answer.message || response.status);
  } catch (e) {
    tripEndAnswer = `Not ended: ${e}`;
  }
  $("t-reset").textContent = tripEndAnswer;
}

// The patient's weight in force (trip/current) and the form that sets it (--allow-patient-weight).
let weightTrip = null;
function showWeight(t) {
  if (t.trip_id !== weightTrip) { $("w-answer").textContent = ""; weightTrip = t.trip_id; }  // the next patient's trip
  const kg = t.mass_kg, given = t.weight_given;
  const known = typeof kg === "number" && Number.isFinite(kg);
  $("t-weight").textContent = !known ? "–" : given === 1 ? `${kg.toFixed(2)} kg` : "not given";
  const segments = t.weight_segments;
  $("t-weight-detail").textContent = !known ? "" : (given === 1 ? "" : `numbers for model.m_kg = ${kg.toFixed(2)} kg`) +
    (typeof segments === "number" && segments > 1 ? ` · ${segments} weights in this trip` : "");
  const w = (config && config.patient_weight) || { form: false };
  $("w-form").hidden = !w.form;
  $("w-how").textContent = w.form ? `Applied from the next sample as a model restart; a weight given mid-trip starts a new segment of its record.`
    : `To give the patient's weight, on the vehicle's computer: ${w.command || "npts-roll start-trip --same-trip --patient-kg KG"}` +
      " (the dashboard was started without --allow-patient-weight).";
}

// The page's own check (the dashboard and the node check again): a number within the node's range.
function weightOf(text) {
  const w = (config && config.patient_weight) || {};
  const lo = w.min_kg ?? 0.3, hi = w.max_kg ?? 10;
  const t = String(text).trim().replace(",", ".");
  if (!/^[0-9]+(\.[0-9]*)?$|^\.[0-9]+$/.test(t)) return { error: `not a weight in kg: "${t}"` };
  const kg = Number(t);
  if (!(Number.isFinite(kg) && kg >= lo && kg <= hi)) return { error: `a weight is ${lo}–${hi} kg, got ${t}` };
  return { kg };
}

async function setWeight(event) {
  event.preventDefault();
  const w = config && config.patient_weight;
  if (!w || !w.form) return;
  const answerEl = $("w-answer"), button = $("w-set");
  const checked = weightOf($("w-kg").value);
  if (checked.error) { answerEl.textContent = `Not set: ${checked.error}`; return; }
  button.disabled = true;
  try {
    const response = await fetch(w.path, { method: "POST", cache: "no-store", body: JSON.stringify({ mass_kg: checked.kg }),
                                           headers: { ...w.header, "Content-Type": "application/json" } });
    const text = await response.text();
    let answer;
    try { answer = JSON.parse(text); } catch (e) { answer = { message: text.trim() }; }
    answerEl.textContent = (response.ok && answer.success ? "Set: " : "Not set: ") + (answer.message || response.status);
  } catch (e) {
    answerEl.textContent = `Not set: ${e}`;
  } finally {
    button.disabled = false;
  }
}

// The vehicle is the namespace's last name (/fleet/ambulance_1 -> ambulance_1); the root says so.
function showVehicle(namespace) {
  const ns = (namespace || "/").replace(/\/+$/, "") || "/";
  const vehicle = ns === "/" ? "root namespace" : ns.split("/").pop();
  $("vehicle").textContent = vehicle;
  $("vehicle").title = `namespace ${ns}`;
  dash.vehicle = vehicle;
  document.title = document.title.replace(/npts-roll dashboard.*$/, `npts-roll dashboard · ${vehicle}`);
}

function onStatus(s) {
  dash.status = s;
  dash.statusMs = Date.now();
  // One level: an alert outranks the node's own OK (its pipeline runs; the patient is over a threshold).
  const level = $("level");
  level.textContent = s.shown_level_name || s.level_name;
  level.className = "pill " + ({ 0: "pill-ok", 1: "pill-warn", 2: "pill-err" }[s.shown_severity ?? s.level] || "pill-err");
  showVehicle(s.namespace);
  $("s-input").textContent = s.input_rate_hz === null ? "–" : s.input_rate_hz.toFixed(0);
  $("s-output").textContent = s.output_rate_hz ? s.output_rate_hz.toFixed(0) : "0";
  $("s-answered").textContent = s.answered === null ? "–" : String(s.answered);
  $("s-keeps").textContent = yesNo(s.keeps_up);
  const own = s.level === null ? "" : `pipeline ${s.level_name}: `;
  $("s-message").textContent = units(s.level === null ? s.message || s.node : `${s.node} · ${own}${s.message || ""}`);
  if (s.stale_for_s !== null && s.stale_for_s !== undefined) dash.staleSinceMs = Date.now() - s.stale_for_s * 1000;
  else if (s.live) dash.staleSinceMs = null;
  dash.everLive = dash.everLive || !!s.ever_live;
  checkLive();
}

function ago(ms) {
  const s = Math.max(0, ms / 1000);
  return s < 120 ? `${s.toFixed(0)} s` : s < 7200 ? `${(s / 60).toFixed(0)} min` : `${(s / 3600).toFixed(1)} h`;
}

// Live: connected, a message within LINK_STALE_MS, and the server's own verdict (the node reports,
// answers samples and publishes its exposure). Anything else greys the numbers and says why.
function checkLive() {
  const now = Date.now(), s = dash.status;
  let why = null;
  const since = dash.lastLiveMs ? ` (live ${ago(now - dash.lastLiveMs)} ago)` : "";
  if (!dash.connected) why = `not connected to the dashboard's WebSocket${since}; retrying`;
  else if (now - dash.lastMessageMs > LINK_STALE_MS) why = `no data from the dashboard for ${ago(now - dash.lastMessageMs)}; reconnecting`;
  else if (!s || dash.statusMs < dash.openedMs) why = "waiting for the node's status";
  else if (now - dash.statusMs > LINK_STALE_MS) why = `no status from the dashboard for ${ago(now - dash.statusMs)}`;
  // Not live for want of a current status: even the node's level shown is an old one.
  document.body.classList.toggle("link-down", why !== null);
  if (why === null && !s.live) why = s.not_live || "the node's data is not live";
  dash.live = why === null;
  dash.notLive = why;
  if (dash.live) dash.lastLiveMs = now;
  document.body.classList.toggle("stale", !dash.live);
  showBanner();
}
setInterval(checkLive, CHECK_MS);
document.addEventListener("visibilitychange", () => { if (!document.hidden) { watchdog(); checkLive(); } });

function showBanner() {
  const s = dash.status || { warnings: [], alerts: [] };
  const item = (text) => { const li = document.createElement("li"); li.textContent = text; return li; };
  $("alert-banner").hidden = s.alerts.length === 0;
  $("alert-title").textContent = "⚠ ALERT: patient exposure above the threshold" + (dash.live ? "" : " (last known, not live)");
  $("alert-list").replaceChildren(...s.alerts.map((a) => item(units(a))));
  document.body.classList.toggle("alerting", s.alerts.length > 0);
  document.title = (s.alerts.length ? "ALERT · " : dash.live ? "" : "NOT LIVE · ") + "npts-roll dashboard" +
    (dash.vehicle ? ` · ${dash.vehicle}` : "");
  $("stale-banner").hidden = dash.live;
  if (!dash.live) {
    $("stale-title").textContent = "NOT LIVE: " + dash.notLive;
    // Since when: the server's account (it saw the data stop), else this page's own (the link went).
    const linkDown = document.body.classList.contains("link-down");
    const seen = [dash.staleSinceMs, linkDown ? dash.lastLiveMs : 0].filter((t) => t);
    const sinceMs = seen.length ? Math.min(...seen) : null;
    dash.staleSinceShownMs = sinceMs || null;
    $("stale-detail").textContent = sinceMs
      ? `Stale since ${clock(sinceMs)} (${ago(Date.now() - sinceMs)}): the numbers below are the last ones received, greyed until live data returns.`
      : dash.everLive || dash.metrics && dash.metrics.stamp_s
        ? "Not live since before this page or the dashboard started: the numbers below are the node's last ones, of unknown age."
        : "No live data received yet.";
  }
  // The node's caveats on its numbers (mounting, rate, lost samples, missing channels), then the
  // status's other warnings, less the not-live reason already shown above.
  const caveats = s.caveats || [];
  $("caveat-banner").hidden = caveats.length === 0;
  $("caveat-list").replaceChildren(...caveats.map((c) => item(units(c))));
  const warnings = s.warnings.filter((w) => w !== dash.notLive && !caveats.includes(w));
  $("warn-banner").hidden = warnings.length === 0;
  $("warn-list").replaceChildren(...warnings.map((w) => item(units(w))));
}

// --- Foxglove WebSocket client --------------------------------------------------------------------

let config = null, nextSubId = 1;
const byTopic = {};

function handlers() {
  const c = config.channels, h = {};
  h[c["dashboard/accel"]] = onAccel;
  h[c["dashboard/metrics"]] = onMetrics;
  h[c["dashboard/status"]] = onStatus;
  if (c["dashboard/trip"]) h[c["dashboard/trip"]] = onTrip;
  for (const k of config.psd_keys) h[c[`dashboard/psd/${k}`]] = onPsd;
  return h;
}

let socket = null, openTimer = null, attempt = 0;

// (Re)connect: the config first (the dashboard may have restarted on another port), then the
// WebSocket. A socket given up on (watchdog, timeout) has its handlers detached, so a late close
// of it never schedules a second connection.
async function connect() {
  if (socket) abandon(socket);
  const mine = ++attempt;
  try {
    const abort = new AbortController();
    const timer = setTimeout(() => abort.abort(), CONNECT_TIMEOUT_MS);
    const response = await fetch("config.json", { cache: "no-store", signal: abort.signal });
    clearTimeout(timer);
    if (response.status === 401 || response.status === 429) {  // network mode, this device not paired
      if (mine !== attempt) return;
      showPairing(response.status === 429 ? "too many wrong tokens: wait a minute" : null);
      setTimeout(connect, RECONNECT_MS * 5);
      return;
    }
    const fresh = await response.json();
    config = fresh;
    dash.config = config;
    showLink();
  } catch (err) {
    if (mine !== attempt) return;
    if (!config) { setPill("dashboard unreachable; retrying", "pill-err"); setTimeout(connect, RECONNECT_MS); return; }
  }
  if (mine !== attempt) return;   // a newer attempt started meanwhile
  showVehicle(config.namespace);
  // wss when the page came over https: the session cookie (Secure, SameSite=Strict) goes with it.
  const url = `${config.tls ? "wss" : "ws"}://${location.hostname}:${config.foxglove_port}`;
  $("ws-url").textContent = url;
  const ws = new WebSocket(url, ["foxglove.websocket.v1", "foxglove.sdk.v1"]);
  socket = ws;
  ws.binaryType = "arraybuffer";
  const subs = {};              // subscription id -> handler
  const decoder = new TextDecoder();
  const wanted = handlers();
  openTimer = setTimeout(() => { if (ws === socket && ws.readyState !== WebSocket.OPEN) reconnectNow(); },
                         CONNECT_TIMEOUT_MS);
  ws.onopen = () => {
    clearTimeout(openTimer);
    dash.advertised = [];       // this connection's channels only: a page left open reconnects for days
    dash.connected = true; dash.lastMessageMs = dash.openedMs = Date.now();
    setPill("connected", "pill-ok"); checkLive();
  };
  ws.onclose = () => {
    if (ws !== socket) return;
    socket = null;
    clearTimeout(openTimer);
    dash.connected = false; setPill("disconnected", "pill-err"); checkLive();
    setTimeout(connect, RECONNECT_MS);
  };
  ws.onmessage = (ev) => {
    dash.lastMessageMs = Date.now();
    try {
      if (typeof ev.data === "string") return onControl(ws, JSON.parse(ev.data), subs, wanted);
      const view = new DataView(ev.data);
      if (view.byteLength < 13 || view.getUint8(0) !== 0x01) return;   // only Message Data is used
      const sub = subs[view.getUint32(1, true)];
      if (!sub) return;
      const msg = JSON.parse(decoder.decode(new Uint8Array(ev.data, 13)));
      dash.messages[sub.topic] = (dash.messages[sub.topic] || 0) + 1;
      sub.handler(msg);
    } catch (err) {
      dash.errors.push(String(err));
      if (dash.errors.length > 20) dash.errors.shift();
    }
  };
}

function abandon(ws) {
  ws.onopen = ws.onclose = ws.onmessage = null;
  try { ws.close(); } catch (err) { /* already closed */ }
  if (ws === socket) socket = null;
  clearTimeout(openTimer);
}

function reconnectNow() {
  if (socket) abandon(socket);
  dash.connected = false; dash.reconnects++;
  setPill("reconnecting", "pill-err"); checkLive();
  connect();
}

// A connection that delivers nothing for LINK_STALE_MS is dead whatever the browser thinks.
function watchdog() {
  if (dash.connected && Date.now() - dash.lastMessageMs > LINK_STALE_MS) reconnectNow();
}
setInterval(watchdog, 1000);

function onControl(ws, msg, subs, wanted) {
  if (msg.op === "serverInfo") {
    dash.serverInfo = msg;
  } else if (msg.op === "advertise") {
    const subscriptions = [];
    for (const ch of msg.channels) {
      dash.advertised.push(ch.topic);
      const handler = wanted[ch.topic];
      if (!handler || byTopic[ch.topic] === ch.id && Object.values(subs).some((s) => s.channelId === ch.id)) continue;
      const id = nextSubId++;
      subs[id] = { topic: ch.topic, channelId: ch.id, handler };
      byTopic[ch.topic] = ch.id;
      subscriptions.push({ id, channelId: ch.id });
      dash.subscribed[ch.topic] = id;
    }
    if (subscriptions.length) ws.send(JSON.stringify({ op: "subscribe", subscriptions }));
  } else if (msg.op === "unadvertise") {
    for (const [id, s] of Object.entries(subs)) if (msg.channelIds.includes(s.channelId)) delete subs[id];
  } else if (msg.op === "status") {
    dash.serverStatus.push(msg.message);
    if (dash.serverStatus.length > 20) dash.serverStatus.shift();
  }
}

// --- the link: encrypted, paired, who is connected ------------------------------------------------

function showPairing(problem) {
  dash.pairing = true;
  setPill("not paired", "pill-err");
  $("pair-banner").hidden = false;
  $("pair-problem").textContent = problem || "";
}

function showLink() {
  dash.pairing = false;
  $("pair-banner").hidden = true;
  const link = $("link");
  const secure = config.tls && config.paired;
  link.textContent = config.insecure ? "NOT ENCRYPTED, NOT PAIRED" : secure ? "encrypted · paired"
                   : config.tls ? "encrypted" : "this machine only";
  link.className = "pill " + (config.insecure ? "pill-err" : "pill-ok");
  $("insecure-banner").hidden = !config.insecure;
}

async function pollDiagnostics() {
  if (!config || dash.pairing) return;
  try {
    const response = await fetch("diagnostics", { cache: "no-store" });
    if (!response.ok) return;
    const d = await response.json();
    dash.diagnostics = d;
    const rows = d.clients.map((c) => {
      const tr = document.createElement("tr");
      for (const v of [c.address, c.since, c.credential, c.subprotocol, String(c.dropped)]) {
        const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
      }
      return tr;
    });
    $("clients").replaceChildren(...rows);
    $("ca-link").hidden = !d.link.ca_fingerprint_sha256;
    $("link-detail").textContent = `${d.link.encrypted ? "TLS" : "no TLS"} · ${d.link.paired ? "pairing required" : "no pairing"}` +
      (d.link.ca_fingerprint_sha256 ? ` · CA SHA-256 ${d.link.ca_fingerprint_sha256}` : "") +
      ` · ${d.refused_websockets} WebSockets refused`;
  } catch (err) { /* the next poll */ }
}
setInterval(pollDiagnostics, 3000);

// The pairing URL carries the token in its fragment (never sent in a request): trade it for the
// session cookie (HttpOnly, so this script never holds it), then drop it from the address bar.
async function pair(token) {
  const response = await fetch("pair", { method: "POST", body: token, cache: "no-store" });
  dash.pairStatus = response.status;
  if (response.ok) { $("pair-banner").hidden = true; return true; }
  showPairing(response.status === 429 ? "too many wrong tokens: wait a minute" : "that token is not this dashboard's");
  return false;
}

async function pairFromUrl() {
  const match = /(?:^#|&)token=([^&]+)/.exec(location.hash);
  if (!match) return;
  history.replaceState(null, "", location.pathname + location.search);
  await pair(decodeURIComponent(match[1]));
}

// A pairing URL opened in a tab that shows the page already only changes its fragment.
window.addEventListener("hashchange", async () => {
  if (!/(?:^#|&)token=/.test(location.hash)) return;
  await pairFromUrl();
  reconnectNow();
});

function pairWithToken(ev) {
  ev.preventDefault();
  const token = $("pair-token").value.trim();
  $("pair-token").value = "";
  if (token) pair(token).then((ok) => { if (ok) reconnectNow(); });
}

function setPill(text, cls) {
  const el = $("connection");
  el.textContent = text;
  el.className = "pill " + cls;
}

async function start() {
  $("pair-form").addEventListener("submit", pairWithToken);
  $("t-end").addEventListener("click", endTrip);
  $("w-form").addEventListener("submit", setWeight);
  makeCharts();
  onMetrics({ vertical: {}, lateral: {} });
  checkLive();
  await pairFromUrl();
  await connect();
}

start().catch((err) => { dash.errors.push(String(err)); setPill("failed: " + err, "pill-err"); });

// The ABA expert console: renders the gateway's pushed state, previews answers as you type and
// sends them. Plain DOM, no build step. Every text from the server is set with textContent, never
// parsed as HTML.
"use strict";

const PAIR_COLOURS = ["#ff2d95", "#00b8f0", "#ff9f1a", "#84cc16", "#8b5cf6", "#14b8a6"];  // unlike the ID masks' colours
const TEMPLATES = ["match ", "overlap ", "align left edge of ", "align right edge of ", "align top of ",
                   "align base of ", "align left and right edges", "pass"];
const token = new URLSearchParams(location.search).get("token") || "";
let ws = null, state = null, selected = null, shownId = null, clockOffset = 0;
let previewTimer = null, lastPreview = null, proposalText = "";
let allFormsOpen = false;  // the folded grammar stays open across previews once the person opened it
const MEMORY_OPS = ["remember", "forget", "unsettle"];
const memoryNotes = new Map();  // row key → {text, bad}: the outcome of that row's last edit, kept across redraws
let memoryStale = false;  // a redraw was skipped while a row's description was being edited
let pressingMemory = false;  // a pointer is down in the memory table

const $ = (id) => document.getElementById(id);
function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v;
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

// A description's clauses: the parser takes them one a line or separated by ";".
function clauses(text) { return String(text || "").split(/\s*[\n;]\s*/).filter(Boolean); }
// Clauses shown on one line (status, lists): "; " between them, never run together.
function inline(text) { return clauses(text).join("; "); }

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${proto}://${location.host}/ws?token=${encodeURIComponent(token)}`);
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "conn on"; };
  ws.onclose = () => {
    $("conn").textContent = "disconnected: retrying"; $("conn").className = "conn off";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    if (msg.type === "state") onState(msg);
    else if (msg.type === "preview") onPreview(msg);
    else if (msg.type === "answered") { $("send-result").textContent = "sent: " + inline(msg.text); }
    else if (msg.type === "memory") setMemoryNote(msg.task, msg.obj, msg.op === "remember" ? "saved" : "", false);
    else if (msg.type === "error") onError(msg);
  };
}

// A refused memory edit is said at its row; any other error under the question's Send button.
function onError(msg) {
  if (MEMORY_OPS.includes(msg.op)) setMemoryNote(msg.task, msg.obj, msg.error, true);
  else $("send-result").textContent = msg.error;
}

function send(obj) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
}

function onState(s) {
  state = s;
  clockOffset = s.now - Date.now() / 1000;
  const pending = s.questions.filter((q) => q.state === "pending");
  const current = s.questions.find((q) => q.id === selected);
  // stay on a question answered elsewhere (it shows who answered) until another one waits
  if (!current || (current.state !== "pending" && pending.length)) selected = pending.length ? pending[0].id : (current ? current.id : null);
  $("pending-count").textContent = pending.length ? `${pending.length} waiting` : "";
  renderQueue(s.questions);
  renderQuestion(s.questions.find((q) => q.id === selected) || null);
  renderEpisodes(s.episodes);
  renderMemory(s.memory);
  tick();  // the countdowns just drawn show their time now, not at the next interval
}

function renderQueue(questions) {
  const ol = $("queue");
  ol.replaceChildren();
  const pending = questions.filter((q) => q.state === "pending");
  $("queue-empty").hidden = pending.length > 0;
  for (const q of pending) {
    const li = el("li", {class: "question" + (q.id === selected ? " selected" : ""), dataset: {id: q.id}},
      el("span", {class: "q-task"}, `${q.task} · step ${q.step}`),
      el("span", {class: "q-reason"}, q.reason),
      el("span", {class: "left", dataset: {deadline: q.deadline}}));
    li.addEventListener("click", () => { selected = q.id; onState(state); });
    ol.append(li);
  }
}

function renderQuestion(q) {
  const box = $("question");
  if (!q) { box.hidden = true; shownId = null; return; }
  box.hidden = false;
  const fresh = q.id !== shownId;
  if (fresh) {
    shownId = q.id;
    lastPreview = null;
    $("answer").value = "";
    $("send-result").textContent = "";
    $("q-title").textContent = `${q.task} — episode ${q.episode}, step ${q.step}`;
    $("q-why").textContent = q.why || q.reason;
    const meta = [`mode entropy ${Number(q.entropy).toFixed(2)}`];
    if (q.description) meta.push(`description in force: “${inline(q.description)}”`);
    $("q-meta").textContent = meta.join(" · ");
    $("q-error").hidden = !q.error;
    $("q-error").textContent = q.error ? `your last answer was not accepted: ${q.error}` : "";
    renderImages(q);
    renderProposal(q.proposal);
    renderPreview(null);
    if (q.proposal && q.state === "pending") { $("answer").value = q.proposal.text; setTimeout(onInput, 0); }
  }
  renderCountdown(q);
  const st = $("q-status");
  if (q.state === "pending") { st.hidden = true; }
  else {
    st.hidden = false;
    st.className = "status " + q.state;
    st.textContent = q.state === "answered" ? `answered by ${q.answered_by}: ${inline(q.answer)}`
      : `timed out: the robot went on with “${inline(q.answer)}”`;
  }
  const open = q.state === "pending";
  $("answer").disabled = !open;
  updateSend();
}

// A pending question's clock runs (tick() redraws every [data-deadline]); once it is answered or
// timed out the clock says so and stops.
function renderCountdown(q) {
  const cd = $("q-countdown");
  cd.classList.toggle("over", q.state !== "pending");
  if (q.state === "pending") {
    cd.dataset.deadline = q.deadline;
    cd.dataset.asked = q.asked_at;
    return;
  }
  delete cd.dataset.deadline;
  cd.querySelector(".left").textContent = q.state === "answered" ? "answered" : "timed out";
  cd.querySelector(".bar").style.width = "0";
}

function renderImages(q) {
  const cams = $("cameras");
  cams.replaceChildren();
  for (const cam of q.cameras || []) {
    const stage = el("div", {class: "stage"});
    const img = el("img", {src: cam.src, alt: `${cam.camera} camera`, width: Math.round(cam.w * 2.5), height: Math.round(cam.h * 2.5)});
    stage.append(img);
    for (const layer of cam.layers) {
      const m = el("div", {class: "layer", dataset: {label: layer.label}});
      m.style.webkitMaskImage = m.style.maskImage = `url("${layer.src}")`;
      stage.append(m);
      const tag = el("span", {class: "tag", dataset: {label: layer.label}}, layer.label);
      tag.style.left = `${(layer.cx * 100).toFixed(1)}%`;
      tag.style.top = `${(layer.cy * 100).toFixed(1)}%`;
      stage.append(tag);
    }
    cams.append(el("figure", {}, stage, el("figcaption", {}, cam.camera +
      (cam.layers.length ? "" : " (no segmentation for this step)"))));
  }
  const cands = $("candidates");
  cands.replaceChildren();
  for (const c of q.candidates || []) {
    const stage = el("div", {class: "stage"},
      el("img", {src: c.src, alt: `retrieved ID frame ${c.rank}`, width: 144, height: 144}));
    for (const layer of c.layers || []) {
      const m = el("div", {class: "layer", dataset: {label: layer.label}});
      m.style.webkitMaskImage = m.style.maskImage = `url("${layer.src}")`;
      stage.append(m);
    }
    const caption = el("figcaption", {}, `#${c.rank}`);
    if (c.mode !== null) {  // the mode in the colour its planned path is drawn in
      const swatch = el("span", {class: "mode", dataset: {mode: String(c.mode)}}, `mode ${c.mode}`);
      if (c.mode_colour) swatch.style.borderColor = c.mode_colour;
      caption.append(" · ", swatch);
    }
    cands.append(el("figure", {class: "candidate"}, stage, caption));
  }
  if (!(q.candidates || []).length) cands.append(el("p", {class: "muted"}, "no ID frames with this question"));
  chips($("in-view"), "in view:", q.vocab.in_view, "ood");
  chips($("id-labels"), "ID labels:", q.vocab.id, "id");
  for (const n of document.querySelectorAll("#id-labels .chip")) {  // the colour each is drawn in above
    const c = (q.id_colours || {})[n.dataset.label];
    if (c) { const sw = el("span", {class: "swatch"}); sw.style.background = c; n.prepend(sw); }
  }
}

function chips(where, title, labels, side) {
  where.replaceChildren(el("span", {class: "muted"}, title));
  for (const lb of labels) where.append(el("span", {class: `chip ${side}`, dataset: {label: lb}}, lb));
}

function renderProposal(p) {
  $("proposal").hidden = !p;
  if (!p) return;
  proposalText = p.text;  // "Use it" puts it in the answer box as it is, a clause a line
  $("proposal-text").textContent = inline(p.text);
  $("proposal-why").textContent = `(${Math.round(100 * p.confidence)} %: ${p.why})`;
}

function renderPreview(msg) {
  const box = $("preview");
  box.replaceChildren();
  document.querySelectorAll(".paired").forEach((n) => { n.classList.remove("paired"); n.style.removeProperty("--c"); });
  if (!msg) return;
  const r = msg.result;
  if (!r.ok) { renderRefusal(box, r); return; }
  box.className = "preview good";
  if (r.mapped) box.append(el("div", {class: "mapped"}, "Understood as the template:"), el("pre", {class: "template"}, r.text));
  if (r.pass) box.append(el("div", {}, "pass: no refinement, the robot keeps what it has"));
  r.pairs.forEach((p, i) => {
    const c = PAIR_COLOURS[i % PAIR_COLOURS.length];
    const row = el("div", {class: "pair", dataset: {ood: p.ood, id: p.id}},
      el("span", {class: "chip ood"}, p.ood), " ⇄ ", el("span", {class: "chip id"}, p.id),
      el("span", {class: "muted"}, ` ${p.kinds.join(", ")}` + (p.in_view ? "" : " (not in view)")));
    row.style.setProperty("--c", c);
    box.append(row);
    for (const n of document.querySelectorAll("#cameras .layer, #cameras .tag, #in-view .chip")) {
      if (n.dataset.label === p.ood) { n.classList.add("paired"); n.style.setProperty("--c", c); }
    }
    for (const n of document.querySelectorAll("#id-labels .chip, #candidates .layer")) {
      if (n.dataset.label === p.id) { n.classList.add("paired"); n.style.setProperty("--c", c); }
    }
  });
}

// An answer that does not read: the error, then what to try (a template for the objects in view,
// or one button per object when the sentence named none of several), the short list of forms,
// and the whole grammar folded away (it is long).
function renderRefusal(box, r) {
  box.className = "preview bad";
  box.append(el("div", {class: "perror"}, r.error));
  if (r.choices && r.choices.length) {
    box.append(el("div", {class: "chips"}, el("span", {class: "muted"}, "which one:"),
      ...r.choices.map((c) => fillButton(c.ood, c.text, "choice"))));
  } else if (r.suggestion) {
    box.append(el("div", {class: "chips"}, el("span", {class: "muted"}, "try:"),
      fillButton(inline(r.suggestion), r.suggestion, "suggested")));
  }
  if (r.forms && r.forms.length) box.append(el("ul", {class: "forms"}, ...r.forms.map((f) => el("li", {}, el("code", {}, f)))));
  if (r.help) {
    const all = el("details", {class: "all-forms"}, el("summary", {}, "all forms"), el("pre", {class: "help"}, r.help));
    all.open = allFormsOpen;
    all.addEventListener("toggle", () => { allFormsOpen = all.open; });
    box.append(all);
  }
}

// A button that puts `text` in the answer box (and previews it).
function fillButton(label, text, cls) {
  const b = el("button", {type: "button", class: `chip ${cls}`}, label);
  b.addEventListener("click", () => { $("answer").value = text; $("answer").focus(); onInput(); });
  return b;
}

function onPreview(msg) {
  if (msg.id !== shownId || msg.text !== $("answer").value) return; // stale
  lastPreview = msg;
  renderPreview(msg);
  updateSend();
}

function updateSend() {
  const q = state && state.questions.find((x) => x.id === shownId);
  const btn = $("send");
  const r = lastPreview && lastPreview.text === $("answer").value ? lastPreview.result : null;
  btn.disabled = !(q && q.state === "pending" && r && r.ok);
  btn.textContent = r && r.ok && r.mapped ? `Send as: ${inline(r.text)}` : "Send";
}

function suggest() {
  const q = state && state.questions.find((x) => x.id === shownId);
  const box = $("suggestions");
  box.replaceChildren();
  if (!q) return;
  const text = $("answer").value;
  const line = text.split(/[\n;]/).pop().replace(/^\s+/, "");
  const low = line.toLowerCase();
  let options;
  const m = low.match(/^(match|overlap|align .+? of) (.*)$/);
  if (m && / (with|to|onto) /.test(m[2] + " ")) {
    const after = m[2].split(/ (?:with|to|onto) /).pop();
    options = q.vocab.id.filter((l) => l.startsWith(after)).map((l) => line.slice(0, line.length - after.length) + l);
  } else if (m) {
    const after = m[2];
    const ood = [...q.vocab.in_view, ...q.vocab.ood.filter((l) => !q.vocab.in_view.includes(l))];
    options = ood.filter((l) => l.startsWith(after)).slice(0, 6).map((l) => `${m[1]} ${l} with `);
  } else {
    options = TEMPLATES.filter((t) => t.startsWith(low) && t !== low);
  }
  for (const o of options.slice(0, 8)) {
    const b = el("button", {type: "button", class: "chip suggestion"}, o.trim() || o);
    b.addEventListener("click", () => {
      $("answer").value = text.slice(0, text.length - line.length) + o;
      $("answer").focus();
      onInput();
    });
    box.append(b);
  }
}

function onInput() {
  suggest();
  updateSend();
  clearTimeout(previewTimer);
  const text = $("answer").value;
  if (!text.trim()) { renderPreview(null); return; }
  previewTimer = setTimeout(() => send({op: "preview", id: shownId, text}), 120);
}

function renderEpisodes(episodes) {
  const box = $("episodes");
  box.replaceChildren();
  for (const ep of episodes) {
    const head = el("div", {class: "ep-head"}, `${ep.task}${ep.condition ? "/" + ep.condition : ""} · ${ep.id}`);
    const d = el("div", {class: "episode", dataset: {id: ep.id}}, head);
    const ol = el("ol", {});
    for (const row of ep.questions) {
      ol.append(el("li", {class: row.state}, `step ${row.step} (${row.reason}): `,
        el("span", {class: "a"}, row.state === "pending" ? "waiting…" : inline(row.answer)),
        row.answered_by ? el("span", {class: "muted"}, ` — ${row.answered_by}`) : ""));
    }
    d.append(ol);
    if (ep.outcome) {
      const o = ep.outcome;
      d.append(el("div", {class: "outcome " + (o.success ? "success" : "failure")},
        `${o.success ? "success" : "failure"} after ${o.steps} steps` + (o.reason ? ` (${o.reason})` : "")));
    } else d.append(el("div", {class: "outcome running"}, "running…"));
    box.append(d);
  }
  if (!episodes.length) box.append(el("p", {class: "muted"}, "No episode yet."));
}

function renderMemory(entries) {
  $("memory-off").hidden = entries !== null;
  const table = $("memory");
  table.hidden = entries === null;
  if (entries === null) return;
  const body = table.tBodies[0];
  // Not while a description is being typed in: a redraw would wipe the edit. Only then: a clicked
  // button keeps the focus, and the table must show what its edit did.
  memoryStale = editingMemory();
  if (memoryStale) return;
  body.replaceChildren();
  if (!entries.length) body.append(el("tr", {}, el("td", {colspan: "4", class: "muted"}, "nothing remembered yet")));
  for (const e of entries) body.append(memoryRow(e));
}

// The redraw held off while a description was edited, once the focus has left the table. Not
// when it went to a button of the table: its edit brings a fresh state (and a refused edit stays
// in its box to be fixed). Nor while a press there is under way (a browser that does not focus
// buttons): the redraw would take away the button about to be clicked.
function redrawHeldMemory() {
  if (memoryStale && !pressingMemory && !$("memory").contains(document.activeElement) && state) renderMemory(state.memory);
}

function editingMemory() {
  const a = document.activeElement;
  return !!a && a.tagName === "TEXTAREA" && $("memory").contains(a);
}

const memoryKey = (task, obj) => JSON.stringify([task, obj]);

function memoryRow(e) {
  const box = el("textarea", {rows: String(Math.max(1, clauses(e.description).length)), spellcheck: "false",
                              "aria-label": `description of ${e.obj}`});
  box.value = clauses(e.description).join("\n");  // a clause a line, as the parser reads it back
  const edit = (op) => {
    setMemoryNote(e.task, e.obj, "", false);
    send({op, task: e.task, obj: e.obj, description: box.value});
  };
  box.addEventListener("keydown", (ev) => {
    if (ev.key === "Enter" && (ev.ctrlKey || ev.metaKey)) { ev.preventDefault(); edit("remember"); }
  });
  const buttons = [button("save", () => edit("remember")), button("forget", () => edit("forget"))];
  if (e.settled) {  // the person had nothing to add when the modes disagreed: that question is not asked again
    buttons.push(button("ask again", () => edit("unsettle"), "ask me again when the modes disagree"));
  }
  const note = memoryNotes.get(memoryKey(e.task, e.obj));
  const said = el("div", {class: "row-note" + (note && note.bad ? " error" : ""), role: "status"}, note ? note.text : "");
  return el("tr", {dataset: {obj: e.obj, task: e.task}},
    el("td", {class: "what"}, el("div", {class: "obj"}, e.obj), el("div", {class: "muted"}, e.task),
      e.settled ? el("div", {class: "settled"}, "settled") : ""),
    el("td", {class: "description"}, box, said),
    el("td", {class: "uses"}, String(e.uses)),
    el("td", {class: "actions"}, ...buttons));
}

function button(text, onClick, title) {
  const b = el("button", title ? {type: "button", title} : {type: "button"}, text);
  b.addEventListener("click", onClick);
  return b;
}

// What became of a row's last edit ("saved", or why it was refused), kept across redraws and
// written into the row in place: a redraw may be held off while its box is being edited.
function setMemoryNote(task, obj, text, bad) {
  const key = memoryKey(task, obj);
  if (text) memoryNotes.set(key, {text, bad}); else memoryNotes.delete(key);
  for (const tr of $("memory").tBodies[0].rows) {
    if (tr.dataset.task !== task || tr.dataset.obj !== obj) continue;
    const said = tr.querySelector(".row-note");
    said.textContent = text;
    said.classList.toggle("error", bad);
  }
}

function tick() {
  const now = Date.now() / 1000 + clockOffset;
  for (const n of document.querySelectorAll("[data-deadline]")) {
    const left = Math.max(0, Number(n.dataset.deadline) - now);
    const target = n.classList.contains("countdown") ? n.querySelector(".left") : n;
    target.textContent = `${Math.ceil(left)} s left`;
    if (n.classList.contains("countdown")) {
      const total = Math.max(1, Number(n.dataset.deadline) - Number(n.dataset.asked));
      n.querySelector(".bar").style.width = `${(100 * left / total).toFixed(1)}%`;
    }
  }
}

document.addEventListener("DOMContentLoaded", () => {
  $("answer").addEventListener("input", onInput);
  $("answer").addEventListener("keydown", (ev) => {
    if (ev.key === "Enter" && (ev.ctrlKey || ev.metaKey)) { ev.preventDefault(); $("answer-form").requestSubmit(); }
  });
  $("answer-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const r = lastPreview && lastPreview.text === $("answer").value ? lastPreview.result : null;
    if (!r || !r.ok) return; // an unparseable answer is not sent
    send({op: "answer", id: shownId, text: r.text});
  });
  $("proposal-use").addEventListener("click", () => {
    $("answer").value = proposalText;
    onInput();
  });
  $("memory").addEventListener("pointerdown", () => { pressingMemory = true; });
  document.addEventListener("pointerup", () => setTimeout(() => { pressingMemory = false; redrawHeldMemory(); }, 0));
  $("memory").addEventListener("focusout", () => setTimeout(redrawHeldMemory, 0));
  setInterval(tick, 250);
  connect();
});

// HILQ console page: shows the console's state and sends a person's answers (no dependencies).
"use strict";

(() => {
  const RETRY_MS = 1000;
  // How the page shows an action it knows by name (MiniGrid's moves); any other name an env
  // declares gets a button of its own name and the key of its number (1, 2, ...).
  const KNOWN = {
    left: { label: "Turn left", arrow: "←", before: true, keys: ["ArrowLeft", "a"], rank: 0 },
    forward: { label: "Forward", arrow: "↑", before: true, keys: ["ArrowUp", "w"], rank: 1 },
    right: { label: "Turn right", arrow: "→", before: false, keys: ["ArrowRight", "d"], rank: 2 },
  };
  let ACTIONS = ["left", "right", "forward"]; // the env's action names (the state's `actions`)
  let KEYS = {};
  const TERMINATIONS = {
    goal: "reached the goal",
    lava: "walked into lava",
    ball: "ran into the ball",
    timeout: "ran out of time",
  };
  const WAITING = {
    loading: ["Loading the study…", "The agent and its estimator are being loaded."],
    agent: ["The agent is playing…", "The page asks you when the agent is unsure."],
    done: ["All episodes played", "Thank you, nothing more to answer."],
    closed: ["The console is closed", "Nothing more to answer; you may close this tab."],
    error: ["The console stopped with an error", "See the message above."],
  };

  const $ = (id) => document.getElementById(id);
  let buttons = {};

  let state = null; // the last state the server sent
  let socket = null;
  let connected = false; // the websocket is open
  let polled = false; // the last GET /api/state answered (the fallback while the socket is down)
  let retryTimer = null;
  let answeredId = null; // the query id already answered: input stays off until it changes

  // -------------------------------------------------------------------------------------------
  // Helpers

  function pendingQuery() {
    if (!state || state.status !== "query" || !state.query) return null;
    return state.query;
  }

  function parseTau(text) {
    const t = String(text ?? "").trim().toLowerCase();
    if (t === "inf" || t === "+inf" || t === "infinity") return Infinity;
    if (t === "-inf" || t === "-infinity") return -Infinity;
    const x = Number.parseFloat(t);
    return Number.isNaN(x) ? null : x;
  }

  function setText(id, text) {
    const el = $(id);
    if (el.textContent !== text) el.textContent = text;
  }

  function plural(n, word, many = `${word}s`) {
    return `${n} ${n === 1 ? word : many}`;
  }

  function inputEnabled() {
    const q = pendingQuery();
    return q !== null && q.id !== answeredId && (connected || polled);
  }

  function updateInput() {
    const on = inputEnabled();
    for (const b of Object.values(buttons)) b.disabled = !on;
    document.body.classList.toggle("can-answer", on);
  }

  function showError(text) {
    const el = $("error");
    el.textContent = text;
    el.hidden = !text;
  }

  // -------------------------------------------------------------------------------------------
  // Rendering

  function renderConnection() {
    document.body.dataset.connected = connected ? "true" : "false";
    const el = $("connection");
    el.classList.toggle("offline", !connected);
    if (connected) {
      el.textContent = "Connected";
    } else if (state && (state.status === "done" || state.status === "closed")) {
      el.textContent = "disconnected, retrying… (the session is over; you may close this tab)";
    } else if (polled) {
      el.textContent = "disconnected, retrying… (meanwhile polling the server every second)";
    } else {
      el.textContent = "disconnected, retrying…";
    }
  }

  // The link's banner and the answer buttons, which follow the link too.
  function renderLink() {
    renderConnection();
    updateInput();
  }

  function renderScore(q) {
    const tauText = q.tau_text ?? state.tau_text ?? "";
    setText("score", q.score_text ?? String(q.score));
    setText("tau", tauText);
    const tau = parseTau(tauText);
    const score = Number(q.score);
    let cmp = "vs";
    if (tau !== null && Number.isFinite(score)) cmp = score > tau ? ">" : "≤";
    setText("score-cmp", cmp);

    // A bar from the smallest to the largest of 0, the score and a finite tau.
    const points = [0];
    if (Number.isFinite(score)) points.push(score);
    if (tau !== null && Number.isFinite(tau)) points.push(tau);
    const lo = Math.min(...points);
    let hi = Math.max(...points);
    hi = hi > lo ? hi + 0.1 * (hi - lo) : lo + 1;
    const pos = (x) => {
      if (x === Infinity) return 100;
      if (x === -Infinity) return 0;
      return (100 * (x - lo)) / (hi - lo);
    };
    const fill = $("score-fill");
    fill.style.width = `${Number.isFinite(score) ? pos(score) : 0}%`;
    fill.classList.toggle("above", tau !== null && score > tau);
    const marker = $("tau-marker");
    marker.hidden = tau === null;
    if (tau !== null) marker.style.left = `${pos(tau)}%`;
    $("score-meter").setAttribute(
      "aria-label",
      `score ${q.score_text ?? q.score} against threshold ${tauText}`,
    );
  }

  function renderQuery(q) {
    const panel = $("query-panel");
    const waiting = $("waiting");
    if (!q) {
      panel.hidden = true;
      for (const id of ["room", "view"]) $(id).removeAttribute("src");
      waiting.hidden = false;
      const [title, detail] = WAITING[state.status] ?? ["Waiting…", ""];
      setText("waiting-title", title);
      setText("waiting-detail", detail);
      return;
    }
    panel.hidden = false;
    waiting.hidden = true;
    const h = state.handover ?? { rule: "steps" };
    // Who holds control, and when it passes back to the agent.
    const back =
      h.rule === "until_safe"
        ? `You keep control until the agent's score falls to ${q.release_text}, or the agent ` +
          `would have done what you did ${plural(h.agree_steps, "step")} in a row, or after ` +
          `${plural(h.max_steps, "step")}; then the agent takes over again.`
        : Number.isInteger(state.expert_handover_steps)
          ? `You hold control for ${plural(state.expert_handover_steps, "step")}; then the ` +
            "agent takes over again."
          : "";
    if (q.new_query) {
      setText("query-kind", "New query: the agent asks you");
      setText(
        "query-detail",
        `Step ${q.t}: the agent's uncertainty is above the threshold. ${back}`,
      );
    } else {
      setText("query-kind", "Hand-over continues: you keep control");
      setText(
        "query-detail",
        `Step ${q.t}: your step ${q.control_step} of this hand-over. ${back}`,
      );
    }
    const room = $("room");
    const view = $("view");
    if (room.getAttribute("src") !== q.room) room.src = q.room;
    if (view.getAttribute("src") !== q.view) view.src = q.view;
    room.alt = `The full room at step ${q.t}`;
    view.alt = `The agent's 5×5 view at step ${q.t}`;
    renderScore(q);
  }

  function describeEpisode(e) {
    const how = TERMINATIONS[e.termination] ?? e.termination;
    const verdict = e.success ? "success" : "failure";
    return (
      `Episode ${e.episode}: the agent ${how} (${verdict}) after ` +
      `${plural(e.length, "step")}, ${plural(e.queries, "query", "queries")} answered.`
    );
  }

  function renderSummary() {
    const el = $("summary");
    if (state.status !== "done") {
      el.hidden = true;
      return;
    }
    const n = state.episodes_done;
    const rate = n > 0 ? ` (${Math.round((100 * state.successes) / n)}%)` : "";
    el.replaceChildren();
    const h = document.createElement("h2");
    h.textContent = "Summary";
    const p = document.createElement("p");
    p.textContent =
      `${n === 1 ? "The episode is" : `All ${n} episodes are`} over: ` +
      `${state.successes} of ${n} succeeded${rate}; ` +
      `you answered ${plural(state.queries, "query", "queries")}.`;
    el.append(h, p);
    el.hidden = false;
  }

  // The buttons, keys and legend of the env's actions (the page's defaults are MiniGrid's).
  function setActions(names) {
    if (!Array.isArray(names) || names.join("\n") === Object.keys(buttons).join("\n")) return;
    ACTIONS = names.slice();
    KEYS = {};
    const group = $("buttons");
    const shown = ACTIONS.map((name, i) => ({ name, i, known: KNOWN[name] }));
    shown.sort((a, b) => (a.known?.rank ?? 3 + a.i) - (b.known?.rank ?? 3 + b.i));
    const legend = [];
    const made = {};
    for (const { name, i, known } of shown) {
      let b = $(`btn-${name}`);
      if (!b) {
        b = document.createElement("button");
        b.id = `btn-${name}`;
        b.type = "button";
        b.dataset.action = name;
        b.disabled = true;
        b.textContent = known ? known.label : name;
        b.addEventListener("click", () => answer(name));
      }
      group.append(b); // in display order
      const keys = known ? known.keys : [String(i + 1)];
      for (const k of keys) KEYS[k] = name;
      b.setAttribute("aria-keyshortcuts", keys.map((k) => (k.length === 1 ? k.toUpperCase() : k)).join(" "));
      legend.push(`${keys.map((k) => (k.length === 1 ? k.toUpperCase() : known.arrow)).join(" / ")} ${known ? known.label.toLowerCase() : name}`);
      made[name] = b;
    }
    for (const old of Object.keys(buttons)) if (!(old in made)) buttons[old].remove();
    buttons = made;
    setText("legend", `Keys: ${legend.join(", ")}.`);
  }

  function render(next) {
    const previous = pendingQuery();
    state = next;
    setActions(state.actions);
    const q = pendingQuery();
    if (answeredId !== null && (q === null || q.id !== answeredId)) answeredId = null;
    if (!previous || !q || previous.id !== q.id) showError("");

    document.body.dataset.status = state.status ?? "";
    document.body.dataset.queryId = q ? String(q.id) : "";

    setText("study", state.study ?? "–");
    setText("method", state.method ?? "–");
    setText("arm", state.arm ?? "–");
    setText("state-tau", state.tau_text ?? "–");

    const episodes = state.episodes ?? 0;
    const i = Math.min(state.episode ?? 0, episodes);
    let progress = i >= 1 ? `Episode ${i} of ${episodes}` : `Episode – of ${episodes}`;
    if (state.status === "done") progress += " (finished)";
    setText("progress", progress);
    const epQ = state.episode_queries ?? 0;
    setText("queries", `${state.queries ?? 0} (${epQ} this episode)`);
    setText("successes", `${state.successes ?? 0} of ${state.episodes_done ?? 0}`);
    setText("episodes-done", `${state.episodes_done ?? 0} of ${episodes}`);
    setText("message", state.message ?? "");

    renderQuery(q);
    const last = state.last_episode;
    setText("last-episode", last ? describeEpisode(last) : "No episode finished yet.");
    renderSummary();

    document.title = q ? "● Your turn — HILQ console" : "HILQ console";
    renderLink();
  }

  // -------------------------------------------------------------------------------------------
  // Answers

  async function postAnswer(id, action) {
    try {
      const r = await fetch("/api/answer", {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ query: id, action }),
      });
      if (!r.ok) {
        const body = await r.json().catch(() => ({}));
        const detail = typeof body.detail === "string" ? body.detail : `HTTP ${r.status}`;
        rejected(detail);
      }
      await pollState();
    } catch (err) {
      rejected(`could not send the answer: ${err}`);
    }
  }

  function rejected(text) {
    showError(`Answer rejected: ${text}`);
    answeredId = null; // let the person answer the pending query (if any) again
    updateInput();
  }

  function answer(action) {
    const q = pendingQuery();
    if (!inputEnabled() || !q || !ACTIONS.includes(action)) return;
    answeredId = q.id;
    updateInput();
    const b = buttons[action];
    b.classList.add("pressed");
    setTimeout(() => b.classList.remove("pressed"), 150);
    if (socket && socket.readyState === WebSocket.OPEN) {
      socket.send(JSON.stringify({ type: "answer", query: q.id, action }));
    } else {
      postAnswer(q.id, action);
    }
  }

  for (const b of document.querySelectorAll("#buttons button")) {
    b.addEventListener("click", () => answer(b.dataset.action));
  }
  setActions(ACTIONS);

  document.addEventListener("keydown", (ev) => {
    if (ev.ctrlKey || ev.altKey || ev.metaKey) return;
    const action = KEYS[ev.key] ?? KEYS[ev.key.toLowerCase()];
    if (!action) return;
    ev.preventDefault(); // no scrolling on arrows
    if (ev.repeat) return; // a held key answers once, not once per auto-repeat
    answer(action);
  });

  // -------------------------------------------------------------------------------------------
  // Connection: a websocket, retried every second; /api/state polled while it is down.

  async function pollState() {
    try {
      const r = await fetch("/api/state", { cache: "no-store" });
      if (!r.ok) throw new Error(`HTTP ${r.status}`);
      const next = await r.json();
      if (connected) return; // the socket came back and is authoritative
      polled = true;
      render(next);
    } catch {
      polled = false; // the server is away; the next retry tries again
      if (!connected) {
        renderLink();
      }
    }
  }

  function scheduleRetry() {
    if (retryTimer !== null) return;
    retryTimer = setTimeout(() => {
      retryTimer = null;
      connect();
      pollState();
    }, RETRY_MS);
  }

  function connect() {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    let ws;
    try {
      ws = new WebSocket(`${scheme}${location.host}/ws`);
    } catch {
      scheduleRetry();
      return;
    }
    socket = ws;
    ws.addEventListener("open", () => {
      if (socket !== ws) return;
      connected = true;
      polled = false;
      renderLink();
    });
    ws.addEventListener("message", (ev) => {
      if (socket !== ws) return;
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch {
        return;
      }
      if (msg.type === "state") {
        const { type, ...next } = msg;
        render(next);
      } else if (msg.type === "error") {
        rejected(msg.message ?? "unknown error");
      }
    });
    ws.addEventListener("close", () => {
      if (socket !== ws) return;
      socket = null;
      connected = false;
      renderLink();
      scheduleRetry();
    });
  }

  renderConnection();
  connect();
})();

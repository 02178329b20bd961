// The labelling page. Plain JavaScript, no build step, no third-party code.
//
// Rules that keep answers safe:
// - The page moves on only after the server says the answer is on disk (HTTP 200).
// - If the server cannot be reached, the answer stays pending and is re-sent every 2 s
//   with the same payload; a 409 ("already answered") on a re-send means an earlier try
//   did reach the disk, so it counts as saved.
// - Nothing about progress is kept in the browser except the labeller id: after a reload
//   or a server restart the server says what is next.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const STORAGE_KEY = "stretch-label-server.labeller";
  const RETRY_MS = 2000;
  const SYNC_MS = 100;        // how often the right video is checked against the left
  const MAX_DRIFT_S = 0.08;   // more drift than this and the follower is re-seeked

  const state = {
    info: null, mode: "pairs", labeller: null, item: null, shownAt: null, shownSig: null,
    broken: false,
    busy: true, pending: null, timer: null,
    revising: false, // the shown item was answered before: the next answer replaces it
    last: null,      // id of the last item answered in this tab, for undo
  };

  // ------------------------------------------------------------------ server

  async function api(method, path, body) {
    const opts = { method, headers: {}, cache: "no-store" };
    if (body !== undefined) {
      opts.headers["Content-Type"] = "application/json";
      opts.body = JSON.stringify(body);
    }
    const resp = await fetch(path, opts); // rejects only when the server is unreachable
    let data;
    try { data = await resp.json(); } catch (e) { data = { error: `HTTP ${resp.status}` }; }
    return { status: resp.status, ok: resp.ok, data };
  }

  function setStatus(text, kind) {
    const el = $("status");
    el.textContent = text || "";
    el.className = kind || "";
  }

  // With a video that failed to load only "skip" / "later" stay live: nobody can judge
  // a pair or a rating from one video or none.
  const WITHOUT_VIDEO = ["skip", "later"];

  function setBusy(busy) {
    state.busy = busy;
    document.querySelectorAll(".answers button").forEach((b) => {
      b.disabled = busy || (state.broken && !WITHOUT_VIDEO.includes(b.dataset.answer));
    });
  }

  function retryLater(fn) {
    clearTimeout(state.timer);
    state.timer = setTimeout(fn, RETRY_MS);
  }

  // ------------------------------------------------------------------ labeller

  function labellerOk(id) {
    return new RegExp(`^(?:${state.info.labeller_pattern})$`).test(id);
  }

  function showOnly(id) {
    for (const s of ["login", "pairs-view", "ratings-view", "finished"]) $(s).hidden = s !== id;
  }

  function showLogin(message) {
    player.stop();
    state.item = null;
    showOnly("login");
    $("who").hidden = true;
    $("progress").hidden = true;
    showWhere("");
    $("login-error").textContent = message || "";
    setStatus("");
    const input = $("labeller-input");
    input.value = state.labeller || "";
    input.focus();
  }

  function setLabeller(id) {
    state.labeller = id;
    localStorage.setItem(STORAGE_KEY, id);
    $("labeller-name").textContent = id;
    $("who").hidden = false;
    $("progress").hidden = false;
  }

  function showWhere(item) {
    $("where").textContent = [item, `dataset ${state.info.dataset}`].filter(Boolean).join(" · ");
  }

  // ------------------------------------------------------------------ videos

  // Keeps several <video> elements looping in step: all start together once all can
  // play, the first one leads and the others are re-seeked when they drift, and a new
  // loop starts when every video has ended (a shorter one holds its last frame).
  const player = {
    videos: [], token: 0, interval: 0, paused: false,

    load(videos, urls) {
      this.stop();
      const token = ++this.token;
      this.videos = videos;
      this.urls = urls;
      this.paused = false;
      state.broken = false;
      let ready = 0;
      videos.forEach((v, i) => {
        v.loop = false;
        v.muted = true;
        v.onended = () => { if (token === this.token) this.maybeRestart(); };
        v.onerror = () => {
          if (token !== this.token) return;
          state.broken = true;
          this.videos.forEach((w) => w.pause());
          setBusy(state.busy);
          setStatus(`Video ${urls[i]} did not load, so this item cannot be judged: press R `
                    + "to try again, or S to skip it.", "error");
        };
        v.oncanplay = () => {
          v.oncanplay = null;
          if (token === this.token && ++ready === videos.length) this.start();
        };
        v.src = urls[i];
        v.load();
      });
    },

    start() {
      for (const v of this.videos) {
        v.currentTime = 0;
        v.play().catch(() => {});
      }
      clearInterval(this.interval);
      this.interval = setInterval(() => this.sync(), SYNC_MS);
    },

    sync() {
      const [lead, ...rest] = this.videos;
      if (!lead || this.paused || lead.paused || lead.ended) return;
      for (const v of rest) {
        if (!v.ended && !v.seeking && Math.abs(v.currentTime - lead.currentTime) > MAX_DRIFT_S) {
          v.currentTime = lead.currentTime;
        }
      }
    },

    maybeRestart() {
      if (!this.paused && this.videos.every((v) => v.ended)) this.start();
    },

    togglePause() {
      this.paused = !this.paused;
      const [lead, ...rest] = this.videos;
      if (!lead) return;
      if (this.paused) {
        this.videos.forEach((v) => v.pause());
      } else {
        rest.forEach((v) => { v.currentTime = lead.currentTime; });
        this.videos.forEach((v) => v.play().catch(() => {}));
      }
    },

    restart() { this.paused = false; this.start(); },

    stop() {
      this.token++;
      clearInterval(this.interval);
      for (const v of this.videos) {
        v.pause();
        v.removeAttribute("src");
        v.load();
      }
      this.videos = [];
    },
  };

  // ------------------------------------------------------------------ items

  function renderProgress(done, total) {
    $("progress-text").textContent = `${done} / ${total} done`;
    $("progress-bar").style.width = total ? `${(100 * done) / total}%` : "0";
  }

  // Show the next unanswered item; {after: id} the next one after id (ratings' "later");
  // {item: id} exactly that item again, to change its answer (undo).
  async function loadNext(opts = {}) {
    clearTimeout(state.timer);
    setBusy(true);
    const q = new URLSearchParams({ labeller: state.labeller, mode: state.mode });
    if (opts.after) q.set("after", opts.after);
    if (opts.item) q.set("item", opts.item);
    let r;
    try {
      r = await api("GET", `/api/next?${q}`);
    } catch (e) {
      setStatus("Cannot reach the labelling server; retrying…", "error");
      retryLater(() => loadNext(opts));
      return;
    }
    if (!r.ok) {
      if (r.status === 400 && /labeller/.test(r.data.error)) { showLogin(r.data.error); return; }
      setStatus(`Error: ${r.data.error}`, "error");
      return;
    }
    renderProgress(r.data.done, r.data.total);
    state.item = r.data.item;
    state.shownAt = r.data.shown_at;
    state.shownSig = r.data.shown_sig;
    state.revising = Boolean(state.item && state.item.answer !== null);
    if (!state.item) {
      player.stop();
      showOnly("finished");
      showWhere("");
      setStatus("");
      return;
    }
    if (state.mode === "pairs") {
      showOnly("pairs-view");
      $("pairs-view").dataset.pairId = state.item.pair_id;
      showWhere(`pair ${state.item.pair_id}`);
      player.load([$("video-left"), $("video-right")],
                  [state.item.left_video, state.item.right_video]);
    } else {
      showOnly("ratings-view");
      $("ratings-view").dataset.trajId = state.item.traj_id;
      showWhere(`video ${state.item.traj_id}`);
      player.load([$("video-single")], [state.item.video]);
    }
    if (state.revising) {
      setStatus(`Changing your answer (it was: ${state.item.answer}). Choose again, `
                + "or press Esc to keep it.", "ok");
    } else {
      setStatus("");
    }
    setBusy(false);
  }

  function undo() {
    if (state.busy || state.pending) return;
    if (!state.last) { setStatus("Nothing to undo in this session yet."); return; }
    loadNext({ item: state.last });
  }

  function answer(value) {
    if (state.busy || !state.item || state.pending) return;
    if (state.mode === "ratings" && value === "later") {
      loadNext({ after: state.item.traj_id }); // not saved: it comes back later
      return;
    }
    const button = document.querySelector(`#${state.mode}-view [data-answer="${value}"]`);
    if (button) { button.classList.add("chosen"); button.blur(); }
    const it = state.item;
    state.pending = state.mode === "pairs"
      ? { path: "/api/answer", body: { labeller: state.labeller, pair_id: it.pair_id,
          left: it.left, right: it.right, label: value, shown_at: state.shownAt,
          shown_sig: state.shownSig } }
      : { path: "/api/rating", body: { labeller: state.labeller, traj_id: it.traj_id,
          rating: Number(value), shown_at: state.shownAt,
          shown_sig: state.shownSig } };
    if (state.revising) state.pending.body.revise = true;
    state.pending.id = it.pair_id || it.traj_id;
    submit();
  }

  async function submit() {
    const pending = state.pending;
    if (!pending) return;
    setBusy(true);
    setStatus("Saving…");
    let r;
    try {
      r = await api("POST", pending.path, pending.body);
    } catch (e) {
      setStatus("Server unreachable: this answer is NOT saved yet. Retrying every 2 s; "
                + "keep this page open.", "error");
      retryLater(submit);
      return;
    }
    document.querySelectorAll(".answers button.chosen").forEach((b) => b.classList.remove("chosen"));
    state.pending = null;
    if (r.ok || r.status === 409) {
      state.last = pending.id;
      setStatus(r.ok ? "Saved." : "Already saved.", "ok");
      // On from the item just answered, so one put off with "later" comes back only
      // after every other unanswered item (the end), not after the next answer.
      loadNext({ after: pending.id });
    } else {
      setStatus(`Not saved: ${r.data.error}`, "error");
      setBusy(false);
    }
  }

  // ------------------------------------------------------------------ input

  const PAIR_KEYS = {
    ArrowLeft: "left", ArrowRight: "right", ArrowDown: "tie", t: "tie", T: "tie",
    ArrowUp: "skip", s: "skip", S: "skip",
  };
  const RATING_KEYS = { 1: "1", 2: "2", 3: "3", 4: "4", 5: "5", s: "later", S: "later" };

  function onKey(e) {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    const tag = e.target && e.target.tagName;
    if (tag === "INPUT" || tag === "TEXTAREA" || !$("login").hidden) return;
    if (e.key === " " || e.key === "r" || e.key === "R") {
      e.preventDefault();
      if (e.key === " ") player.togglePause();
      else if (state.broken) player.load(player.videos, player.urls);  // try the videos again
      else player.restart();
      return;
    }
    if (e.key === "Backspace" || e.key === "u" || e.key === "U") {
      e.preventDefault();
      undo();
      return;
    }
    if (e.key === "Escape" && state.revising && !state.busy && !state.pending) {
      loadNext();
      return;
    }
    const value = (state.mode === "pairs" ? PAIR_KEYS : RATING_KEYS)[e.key];
    if (value === undefined) return;
    e.preventDefault(); // arrow keys would scroll
    if (!e.repeat) answer(value);
  }

  function onLogin(e) {
    e.preventDefault();
    const id = $("labeller-input").value.trim();
    if (!labellerOk(id)) {
      $("login-error").textContent = `A labeller id is ${state.info.labeller_rule}.`;
      return;
    }
    $("labeller-input").blur(); // a hidden input keeping focus would swallow the keys
    setLabeller(id);
    loadNext();
  }

  async function init() {
    let r;
    try {
      r = await api("GET", "/api/info");
    } catch (e) {
      setStatus("Cannot reach the labelling server; retrying…", "error");
      retryLater(init);
      return;
    }
    if (!r.ok) {  // e.g. 401: this server takes invited labellers only
      setStatus(`Error: ${r.data.error}`, "error");
      return;
    }
    state.info = r.data;
    state.mode = r.data.mode;
    document.body.dataset.mode = state.mode;
    if (state.mode === "ratings") $("title").textContent = "How human-like is the robot?";
    document.title = `${$("title").textContent} (${r.data.dataset})`;
    showWhere("");
    if (r.data.labeller) {  // an invite link: the server knows who this is
      setLabeller(r.data.labeller);
      $("change-labeller").hidden = true;
      loadNext();
      return;
    }
    const saved = localStorage.getItem(STORAGE_KEY);
    if (saved && labellerOk(saved)) {
      setLabeller(saved);
      loadNext();
    } else {
      showLogin();
    }
  }

  document.addEventListener("DOMContentLoaded", () => {
    $("login-form").addEventListener("submit", onLogin);
    $("undo").addEventListener("click", (e) => { e.currentTarget.blur(); undo(); });
    $("change-labeller").addEventListener("click", () => {
      if (state.pending) {
        setStatus("Wait until the last answer is saved before changing labeller.", "error");
      } else {
        showLogin();
      }
    });
    document.querySelectorAll(".answers button").forEach((b) => {
      b.addEventListener("click", () => answer(b.dataset.answer));
    });
    document.addEventListener("keydown", onKey);
    init();
  });
})();

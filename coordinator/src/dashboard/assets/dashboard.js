// twintune dashboard: keeps the page current from its server-sent events
// (each event swaps one fragment in) and asks before a cancel or an e-stop.
(() => {
  "use strict";
  const conn = document.getElementById("conn");
  const say = (text, cls) => {
    if (conn) { conn.textContent = text; conn.className = "conn " + cls; }
  };
  document.addEventListener("submit", (e) => {
    const q = e.target.dataset.confirm;
    if (q && !window.confirm(q)) e.preventDefault();
  });
  const src = document.body.dataset.live;
  if (!src || !window.EventSource) return;
  const events = new EventSource(src);
  events.addEventListener("swap", (e) => {
    const m = JSON.parse(e.data);
    const el = document.getElementById(m.id);
    if (el) el.innerHTML = m.html;
    document.body.dataset.updated = String(Date.now());
  });
  events.onopen = () => say("live", "on");
  events.onerror = () => say("reconnecting…", "off");
})();

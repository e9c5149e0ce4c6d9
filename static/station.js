// Small behaviours of the station pages: live run panel (server-sent events), dialogs,
// keyboard shortcuts, and uPlot charts drawn from JSON embedded in the page.
"use strict";

(function () {
  let source = null;

  function swapPanel(html) {
    const old = document.getElementById("panel");
    if (!old) return;
    const focusedId = document.activeElement && document.activeElement.id;
    const dialogOpen = old.querySelector("dialog[open]");
    if (dialogOpen) return; // never yank the confirmation away while the operator reads it
    const tmp = document.createElement("div");
    tmp.innerHTML = html;
    const fresh = tmp.firstElementChild;
    old.replaceWith(fresh);
    if (window.htmx) htmx.process(fresh);
    const again = focusedId && document.getElementById(focusedId);
    const auto = fresh.querySelector("[autofocus]");
    if (again) again.focus(); else if (auto) auto.focus();
    connectLive();
  }

  // Every panel, idle or not, listens: a run started from another screen appears, and so
  // does its end (app/pages/live.py). A broken stream is opened again, backing off.
  let retryMs = 1000;

  function connectLive() {
    const panel = document.getElementById("panel");
    if (!panel) {
      if (source) { source.close(); source = null; }
      return;
    }
    if (source) return;
    const es = new EventSource("/run/events" + (panel.dataset.live === "1" ? "?live=1" : ""));
    source = es;
    es.addEventListener("open", () => { retryMs = 1000; });
    es.addEventListener("panel", (e) => swapPanel(e.data));
    es.addEventListener("end", () => { es.close(); if (source === es) source = null; });
    es.addEventListener("error", () => {
      es.close();
      if (source !== es) return;
      source = null;
      setTimeout(connectLive, retryMs);
      retryMs = Math.min(retryMs * 2, 60000);
    });
  }

  document.addEventListener("click", (e) => {
    const open = e.target.closest("[data-dialog]");
    if (open) {
      const d = document.getElementById(open.dataset.dialog);
      if (d) d.showModal();
    }
    if (e.target.closest("[data-print]")) window.print();
    const close = e.target.closest("[data-close]");
    if (close) {
      const d = document.getElementById(close.dataset.close);
      if (d) d.close();
    }
  });

  document.addEventListener("keydown", (e) => {
    if (e.key === "Escape" && !document.querySelector("dialog[open]")) {
      const esc = document.querySelector("[data-escape]");
      if (esc) { e.preventDefault(); esc.click(); }
    }
  });

  document.addEventListener("htmx:afterSwap", connectLive);

  // Charts: <div class="chart" data-src="ID"> with <script type="application/json" id="ID">
  // holding {"title", "x_label", "y_label", "series": [{"label", "color", "points", "bars",
  // "dash", "err"}], "data": [[x...], [y...], ...]} and optionally "time" (x in seconds
  // since 1970), "log" (log-log axes), "x_range", "y_range", "lines_x": [{"value", "label", "color"}]
  // (app/trend_charts.py). `err` is each point's sigma, drawn as a bar; after drawing, the
  // element says how many bars and vertical lines it drew (data-error-bars, data-lines).
  function drawExtras(u, spec, el) {
    const ctx = u.ctx, px = window.devicePixelRatio || 1;
    let bars = 0, lines = 0;
    ctx.save();
    spec.series.forEach((s, i) => {
      if (!s.err) return;
      const xs = spec.data[0], ys = spec.data[i + 1];
      ctx.strokeStyle = s.color; ctx.lineWidth = 1.5 * px;
      for (let k = 0; k < xs.length; k++) {
        if (ys[k] == null || s.err[k] == null) continue;
        const x = u.valToPos(xs[k], "x", true);
        const lo = u.valToPos(ys[k] - s.err[k], "y", true), hi = u.valToPos(ys[k] + s.err[k], "y", true);
        ctx.beginPath();
        ctx.moveTo(x, lo); ctx.lineTo(x, hi);
        ctx.moveTo(x - 4 * px, lo); ctx.lineTo(x + 4 * px, lo);
        ctx.moveTo(x - 4 * px, hi); ctx.lineTo(x + 4 * px, hi);
        ctx.stroke();
        bars++;
      }
    });
    (spec.lines_x || []).forEach((l) => {
      const x = u.valToPos(l.value, "x", true), top = u.bbox.top, bottom = top + u.bbox.height;
      ctx.strokeStyle = l.color; ctx.fillStyle = l.color; ctx.lineWidth = 1.5 * px;
      ctx.setLineDash([6 * px, 4 * px]);
      ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, bottom); ctx.stroke();
      ctx.setLineDash([]);
      ctx.font = `${11 * px}px sans-serif`;
      ctx.fillText(l.label, x + 3 * px, top + 12 * px);
      lines++;
    });
    ctx.restore();
    el.dataset.errorBars = String(bars);
    el.dataset.lines = String(lines);
  }

  function drawCharts(root) {
    if (!window.uPlot) return;
    root.querySelectorAll("div.chart:not([data-drawn])").forEach((el) => {
      const spec = JSON.parse(document.getElementById(el.dataset.src).textContent);
      const width = Math.max(320, el.clientWidth || 480);
      const fixed = (r) => (r ? () => r : undefined);
      const opts = {
        title: spec.title, width: width, height: 260,
        // Times are shown in UTC, as the station stores and labels them.
        tzDate: (ts) => uPlot.tzDate(new Date(ts * 1e3), "Etc/UTC"),
        // `log`: both axes logarithmic (the Allan deviation, app/noise_charts.py).
        scales: { x: { time: !!spec.time, range: fixed(spec.x_range), distr: spec.log ? 3 : 1 },
                  y: { range: fixed(spec.y_range), distr: spec.log ? 3 : 1 } },
        axes: [{ label: spec.x_label }, { label: spec.y_label || "" }],
        series: [{ label: spec.x_label }].concat(spec.series.map((s) => {
          const one = { label: s.label, stroke: s.color, width: 1,
                        points: { show: !!s.points, size: 7, fill: s.color } };
          if (s.bars) { one.paths = uPlot.paths.bars({ size: [0.9] }); one.fill = s.color + "88"; }
          else if (s.points) one.paths = () => null;
          if (s.dash) { one.dash = [8, 5]; one.width = 1.5; }
          return one;
        })),
        hooks: { draw: [(u) => drawExtras(u, spec, el)] },
      };
      new uPlot(opts, spec.data, el);
      el.dataset.drawn = "1";
    });
  }

  document.addEventListener("DOMContentLoaded", () => { connectLive(); drawCharts(document); });
  document.addEventListener("htmx:afterSettle", (e) => drawCharts(e.target));
})();

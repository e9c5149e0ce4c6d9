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

  function connectLive() {
    const panel = document.getElementById("panel");
    const live = panel && panel.dataset.live === "1";
    if (live && !source) {
      source = new EventSource("/run/events");
      source.addEventListener("panel", (e) => swapPanel(e.data));
      source.addEventListener("end", () => { source.close(); source = null; });
    } else if (!live && source) {
      source.close();
      source = null;
    }
  }

  document.addEventListener("click", (e) => {
    const open = e.target.closest("[data-dialog]");
    if (open) {
      const d = document.getElementById(open.dataset.dialog);
      if (d) d.showModal();
    }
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
  // holding {"title", "x_label", "series": [{"label", "color"}], "data": [[x...], [y...], ...]}.
  function drawCharts(root) {
    if (!window.uPlot) return;
    root.querySelectorAll("div.chart:not([data-drawn])").forEach((el) => {
      const spec = JSON.parse(document.getElementById(el.dataset.src).textContent);
      const width = Math.max(320, el.clientWidth || 480);
      const opts = {
        title: spec.title, width: width, height: 260,
        scales: { x: { time: false } },
        axes: [{ label: spec.x_label }, { label: spec.y_label || "" }],
        series: [{ label: spec.x_label }].concat(spec.series.map((s) => {
          const one = { label: s.label, stroke: s.color, width: 1, points: { show: !!s.points } };
          if (s.bars) { one.paths = uPlot.paths.bars({ size: [0.9] }); one.fill = s.color + "88"; }
          else if (s.points) one.paths = () => null;
          return one;
        })),
      };
      new uPlot(opts, spec.data, el);
      el.dataset.drawn = "1";
    });
  }

  document.addEventListener("DOMContentLoaded", () => { connectLive(); drawCharts(document); });
  document.addEventListener("htmx:afterSettle", (e) => drawCharts(e.target));
})();

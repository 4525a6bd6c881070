// torchikkt: the multipliers of one track over time (an SVG line plot), the steps where its
// constraints are active shaded (equalities red, inequalities orange), a cursor at the
// current step. Shared by the 3-D viewer and the 2-D plot page.
window.torchikktMultiplierPlot = function (svg, data) {
  "use strict";
  const NS = "http://www.w3.org/2000/svg";
  const T = data.T;
  const W = Number(svg.getAttribute("width")), H = Number(svg.getAttribute("height"));
  const PAD = { l: 58, r: 8, t: 10, b: 22 };
  const palette = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"];
  const kindOf = {};
  data.constraints.forEach((c) => (kindOf[c.name] = c.type));
  const sx = (t) => PAD.l + ((W - PAD.l - PAD.r) * t) / Math.max(T, 1);
  let cursor = null;

  function el(name, attrs, parent) {
    const e = document.createElementNS(NS, name);
    Object.entries(attrs).forEach(([k, v]) => e.setAttribute(k, v));
    if (parent) parent.appendChild(e);
    return e;
  }
  function text(attrs, content) {
    const t = el("text", Object.assign({ "font-size": 10 }, attrs), svg);
    t.textContent = content;
    return t;
  }

  function draw(k) {
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    el("rect", { x: 0, y: 0, width: W, height: H, fill: "white" }, svg);
    const tr = data.tracks[k];
    const series = [];
    Object.entries(tr.multipliers).forEach(([name, lam]) => {
      const m = lam.values.length ? lam.values[0].length : 0;
      for (let j = 0; j < m; j++) {
        const pts = lam.steps.map((s, i) => [s, lam.values[i][j]]);
        if (pts.some((p) => Math.abs(p[1]) > 1e-12)) {
          series.push({ name: m > 1 ? `${name}[${j}]` : name, pts });
        }
      }
    });
    let lo = 0, hi = 0;
    series.forEach((s) => s.pts.forEach((p) => { lo = Math.min(lo, p[1]); hi = Math.max(hi, p[1]); }));
    if (hi - lo < 1e-12) { lo -= 1; hi += 1; }
    const sy = (v) => PAD.t + ((H - PAD.t - PAD.b) * (hi - v)) / (hi - lo);
    Object.entries(tr.active).forEach(([name, steps]) => {
      const fill = kindOf[name] === "equality" ? "#f4c7c3" : "#fde9c3";
      steps.forEach((s) => el("rect", { x: sx(s - 0.5), y: PAD.t, width: sx(1) - sx(0),
        height: H - PAD.t - PAD.b, fill, "fill-opacity": 0.6, class: "active-band" }, svg));
    });
    el("line", { x1: sx(0), x2: sx(T), y1: sy(0), y2: sy(0), stroke: "#888" }, svg);
    el("line", { x1: PAD.l, x2: PAD.l, y1: PAD.t, y2: H - PAD.b, stroke: "#888" }, svg);
    [lo, hi].forEach((v) => text({ x: PAD.l - 4, y: sy(v) + 4, "text-anchor": "end" }, v.toPrecision(2)));
    text({ x: W - PAD.r, y: H - 6, "text-anchor": "end" }, "step");
    text({ x: PAD.l, y: H - 6 }, "0");
    series.forEach((s, i) => {
      const color = palette[i % palette.length];
      el("polyline", { points: s.pts.map((p) => `${sx(p[0])},${sy(p[1])}`).join(" "),
        fill: "none", stroke: color, "stroke-width": 1.5, class: "multiplier" }, svg);
      // a stem per step (side by side across series): a force at one step stays visible
      const dx = (i - (series.length - 1) / 2) * Math.min(4, (sx(1) - sx(0)) / (series.length + 1));
      s.pts.forEach((p) => {
        el("line", { x1: sx(p[0]) + dx, x2: sx(p[0]) + dx, y1: sy(0), y2: sy(p[1]), stroke: color,
          "stroke-width": 3, "stroke-opacity": 0.75 }, svg);
        el("circle", { cx: sx(p[0]) + dx, cy: sy(p[1]), r: 2, fill: color }, svg);
      });
      text({ x: PAD.l + 6 + 100 * (i % 4), y: PAD.t + 10 + 11 * Math.floor(i / 4), fill: color }, s.name);
    });
    if (!series.length) {
      text({ x: W / 2, y: H / 2, "text-anchor": "middle", fill: "#666" },
        Object.keys(tr.multipliers).length ? "all multipliers are 0" : "no multipliers for this track");
    }
    cursor = el("line", { y1: PAD.t, y2: H - PAD.b, stroke: "black", "stroke-width": 1.5,
      id: "torchikkt-cursor" }, svg);
  }

  function at(t) {
    if (cursor) { cursor.setAttribute("x1", sx(t)); cursor.setAttribute("x2", sx(t)); }
  }

  function activeAt(k, t) {
    const tr = data.tracks[k];
    return Object.entries(tr.active).filter(([, s]) => s.includes(t)).map(([n]) => ({ name: n, type: kindOf[n] }));
  }
  return { draw, at, activeAt, kindOf };
};

// The time controls of both pages: slider, play button, track choice, step label, active
// constraints, the multiplier plot; onStep(t) draws the scene at step t.
window.torchikktControls = function (data, onStep) {
  "use strict";
  const T = data.T;
  const slider = document.getElementById("torchikkt-time");
  const label = document.getElementById("torchikkt-step");
  const activeText = document.getElementById("torchikkt-active");
  const select = document.getElementById("torchikkt-track");
  const plot = window.torchikktMultiplierPlot(document.getElementById("torchikkt-multipliers"), data);
  slider.max = T;
  data.tracks.forEach((tr, k) => {
    const o = document.createElement("option");
    o.value = k;
    o.textContent = `${tr.kind} ${tr.name}`;
    select.appendChild(o);
  });
  const firstPlan = data.tracks.findIndex((tr) => tr.kind === "plan");
  select.value = String(firstPlan >= 0 ? firstPlan : 0);
  const state = { step: 0, track: Number(select.value), ready: false, setStep, plot };

  function setStep(t) {
    t = Math.max(0, Math.min(T, Math.round(Number(t))));
    slider.value = t;
    state.step = t;
    state.track = Number(select.value);
    onStep(t, state.track);
    const on = plot.activeAt(state.track, t).map((c) => `${c.name} (${c.type})`);
    const time = data.dt ? ` · ${(t * data.dt).toFixed(2)} s` : "";
    label.textContent = `step ${t} / ${T}${time}`;
    activeText.textContent = on.length ? `active: ${on.join(", ")}` : "no constraint active";
    plot.at(t);
  }

  let timer = null;
  const play = document.getElementById("torchikkt-play");
  play.addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; play.textContent = "play"; return; }
    play.textContent = "pause";
    timer = setInterval(() => setStep(state.step >= T ? 0 : state.step + 1), 1000 * (data.dt || 0.1));
  });
  slider.addEventListener("input", () => setStep(slider.value));
  select.addEventListener("change", () => { plot.draw(Number(select.value)); setStep(state.step); });
  plot.draw(state.track);
  return state;
};

// torchikkt 2-D plot: a torchikkt.view JSON of a 2-D state drawn as SVG (see plot2d.py).
(function () {
  "use strict";
  const data = JSON.parse(document.getElementById("torchikkt-data").textContent);
  const svg = document.getElementById("torchikkt-plane");
  const NS = "http://www.w3.org/2000/svg";
  const W = Number(svg.getAttribute("width")), H = Number(svg.getAttribute("height")), M = 36;
  function el(name, attrs, parent) {
    const e = document.createElementNS(NS, name);
    Object.entries(attrs).forEach(([k, v]) => e.setAttribute(k, v));
    (parent || svg).appendChild(e);
    return e;
  }
  const rgb = (c) => `rgb(${Math.round(255 * c[0])},${Math.round(255 * c[1])},${Math.round(255 * c[2])})`;
  const f32 = (s) => {
    const raw = atob(s);
    const b = new Uint8Array(raw.length);
    for (let i = 0; i < raw.length; i++) b[i] = raw.charCodeAt(i);
    return new Float32Array(b.buffer);
  };
  // marker poses are column-major 4x4: the translation is entries 12, 13
  const markers = data.tracks.map((tr) => tr.markers.map((m) => ({ m, p: f32(m.poses) })));
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  const grow = (x, y) => { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); };
  data.tracks.forEach((tr) => tr.x.forEach((p) => grow(p[0], p[1])));
  markers.forEach((ms) => ms.forEach(({ m, p }) => { if (m.kind === "point") grow(p[12], p[13]); }));
  const span = Math.max(x1 - x0, y1 - y0, 1e-9) * 1.1;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const scale = Math.min(W - 2 * M, H - 2 * M) / span;
  const X = (x) => W / 2 + (x - cx) * scale;
  const Y = (y) => H / 2 - (y - cy) * scale;
  el("rect", { x: 0, y: 0, width: W, height: H, fill: "white", stroke: "#ccc" });
  const names = data.state_names;
  const lx = el("text", { x: W - 6, y: H - 6, "text-anchor": "end", "font-size": 11 });
  lx.textContent = names[0];
  const ly = el("text", { x: 6, y: 14, "font-size": 11 });
  ly.textContent = names[1];
  const colors = ["#1f77b4", "#2ca02c", "#9467bd", "#d62728", "#ff7f0e", "#17becf", "#8c564b"];
  let planIndex = 0;
  const dots = data.tracks.map((tr) => {
    const ghost = tr.kind === "demo";
    const color = ghost ? "#888" : colors[planIndex++ % colors.length];
    el("polyline", { points: tr.x.map((p) => `${X(p[0])},${Y(p[1])}`).join(" "), fill: "none",
      stroke: color, "stroke-width": ghost ? 1.2 : 2, "stroke-opacity": ghost ? 0.5 : 1,
      class: ghost ? "demo" : "plan" });
    return { color, dot: el("circle", { r: ghost ? 3 : 5, fill: color, stroke: "none",
      "fill-opacity": ghost ? 0.6 : 1, class: "now" }) };
  });
  const layer = el("g", { id: "torchikkt-targets" });

  function drawTargets(k, t) {
    while (layer.firstChild) layer.removeChild(layer.firstChild);
    let lines = 0;
    markers[k].forEach(({ m, p }) => {
      const on = m.steps.includes(t);
      const color = rgb(m.color);
      const op = on ? 1 : 0.3;
      if (m.kind === "point") {
        const u = X(p[12]), v = Y(p[13]);
        el("path", { d: `M${u - 6},${v - 6}L${u + 6},${v + 6}M${u - 6},${v + 6}L${u + 6},${v - 6}`,
          stroke: color, "stroke-width": on ? 3 : 1.5, "stroke-opacity": op }, layer);
        const label = el("text", { x: u + 8, y: v - 6, "font-size": 10, fill: color, "fill-opacity": op }, layer);
        label.textContent = m.name;
      } else if (m.kind === "hline" || m.kind === "vline") {
        const h = m.kind === "hline";
        const c = h ? Y(p[13]) : X(p[12]);
        el("line", h ? { x1: 0, x2: W, y1: c, y2: c } : { x1: c, x2: c, y1: 0, y2: H },
          layer).setAttribute("style", `stroke:${color};stroke-width:${on ? 2.5 : 1};stroke-opacity:${op};stroke-dasharray:6 4`);
        const label = el("text", h ? { x: 4 + 110 * lines, y: c - 4 } : { x: c + 4, y: H - 20 - 12 * lines }, layer);
        lines++;
        label.setAttribute("font-size", 10);
        label.setAttribute("fill", color);
        label.textContent = m.name;
      }
    });
  }

  function draw(t, k) {
    drawTargets(k, t);
    data.tracks.forEach((tr, i) => {
      const p = tr.x[t];
      const d = dots[i].dot;
      d.setAttribute("cx", X(p[0]));
      d.setAttribute("cy", Y(p[1]));
      const act = controls ? controls.plot.activeAt(i, t) : [];
      const eq = act.some((c) => c.type === "equality");
      d.setAttribute("stroke", eq ? "#e00" : act.length ? "#f90" : "none");
      d.setAttribute("stroke-width", act.length ? 3 : 0);
    });
  }
  let controls = null;
  controls = window.torchikktControls(data, draw);
  window.torchikkt = controls;
  controls.data = data;
  controls.setStep(0);
  controls.ready = true;
})();

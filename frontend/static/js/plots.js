// Small plots drawn as SVG (or canvas for heat maps): no library, no network.
//
// <line-plot>   .series = [{name, points: [[x, y], ...]}]      (loss curves, sketches)
// <bar-plot>    .histogram = {counts, edges} | .bars = [{label, value}]
// <heat-map>    .grid = [[count, ...], ...] (rows top to bottom), .extent = metres
// <range-plot>  .groups = [{label, items: [{name, median, p25, p75}]}]  (paper-style results)
// Attributes: title, x-label, y-label, height.

const NS = "http://www.w3.org/2000/svg";
export const COLORS = ["#2f6fdf", "#e0651c", "#1d8a4a", "#b0339b", "#7a5af8", "#c83232", "#0f9ab0", "#8a6d00"];

function svg(tag, attrs = {}, text) {
  const node = document.createElementNS(NS, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (text !== undefined) node.textContent = text;
  return node;
}

/**
 * [lo, hi] widened when it is empty or tiny next to its values, so that the scale and its
 * ticks stay readable: all-zero data gets 0..1, a constant v gets v ± |v|/2.
 */
export function span(lo, hi) {
  if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [lo, hi];
  if (hi - lo > 1e-9 * Math.max(Math.abs(lo), Math.abs(hi))) return [lo, hi];
  const mid = (lo + hi) / 2;
  if (Math.abs(mid) < 1e-12) return [0, 1];
  return [mid - Math.abs(mid) / 2, mid + Math.abs(mid) / 2];
}

/** About `count` round tick values covering [lo, hi]. */
export function ticks(lo, hi, count = 5) {
  if (!Number.isFinite(lo) || !Number.isFinite(hi)) return [];
  [lo, hi] = span(lo, hi);
  const raw = (hi - lo) / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const out = [];
  // k * step, not a running sum, and rounded to significant digits, not decimals:
  // toFixed(10) turned 2.5e-10 into 3e-10.
  for (let k = Math.ceil(lo / step - 1e-9); k * step <= hi + step * 1e-9; k++) out.push(+(k * step).toPrecision(12));
  return out;
}

function fmt(v) {
  const a = Math.abs(v);
  if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential(1);
  return String(+v.toPrecision(4));
}

const LEGEND_ROW = 14;

/** Legend entries flowed into rows (x in SVG units, row index); drawn above the plotted area. */
function legendLayout(names, width) {
  const items = [];
  let x = 4;
  let row = 0;
  for (const name of names) {
    const w = 16 + Math.ceil(name.length * 6.2) + 12;
    if (x > 4 && x + w > width - 4) { x = 4; row += 1; }
    items.push({name, x, row});
    x += w;
  }
  return {items, rows: items.length ? row + 1 : 0};
}

class Plot extends HTMLElement {
  connectedCallback() { this.draw(); }

  /** Drawing width in SVG units: the element's width, so text stays at its CSS size. */
  get plotWidth() {
    return Math.max(260, Math.min(900, Math.round(this.clientWidth || 420)));
  }

  frame(width, height) {
    this.replaceChildren();
    delete this.dataset.empty;
    const root = svg("svg", {viewBox: `0 0 ${width} ${height}`, class: "plot", role: "img"});
    const title = this.getAttribute("title");
    if (title) {
      root.setAttribute("aria-label", title);
      root.append(svg("text", {x: 4, y: 13, class: "title"}, title));
    }
    this.append(root);
    return root;
  }

  /** Where the legend starts: under the title, if there is one. */
  get legendTop() { return this.getAttribute("title") ? 16 : 2; }

  /** Top of the plotted area, below the title and `rows` legend rows. */
  plotTop(rows) { return Math.max(24, this.legendTop + rows * LEGEND_ROW + 10); }

  /** The legend in its own rows above the plotted area, so it never covers the data. */
  legend(root, layout, colorOf, {bar = false} = {}) {
    for (const [i, item] of layout.items.entries()) {
      const y = this.legendTop + item.row * LEGEND_ROW + 11;
      const swatch = bar ? {y: y - 8, height: 9} : {y: y - 5, height: 3};
      root.append(svg("rect", {x: item.x, width: 10, fill: colorOf(i), ...swatch}));
      root.append(svg("text", {x: item.x + 14, y, "data-legend": item.name}, item.name));
    }
  }

  /** Left margin wide enough for the longest y tick label, so none is cut off. */
  leftMargin(labels, least) {
    return Math.max(least, 10 + Math.ceil(Math.max(0, ...labels.map((t) => t.length)) * 6.5));
  }

  axes(root, box, xs, ys, {xFormat = fmt, yFormat = fmt} = {}) {
    const {x0, x1, y0, y1, sx, sy} = box;
    root.append(svg("line", {x1: x0, y1: y1, x2: x1, y2: y1, stroke: "#b9c0cc"}));
    root.append(svg("line", {x1: x0, y1: y0, x2: x0, y2: y1, stroke: "#b9c0cc"}));
    for (const t of ys) {
      const y = sy(t);
      root.append(svg("line", {x1: x0, y1: y, x2: x1, y2: y, stroke: "#eef0f4"}));
      root.append(svg("text", {x: x0 - 4, y: y + 3, "text-anchor": "end", "data-tick": "y"}, yFormat(t)));
    }
    const width = Number(root.getAttribute("viewBox").split(" ")[2]);
    for (const t of xs) {
      // Centred under its value unless that would cut it off at an edge (the last tick was).
      const label = xFormat(t);
      const half = (String(label).length * 6.2) / 2;
      const x = sx(t);
      const anchor = x + half > width - 2 ? "end" : x - half < 2 ? "start" : "middle";
      const at = anchor === "end" ? Math.min(x + half, width - 2) : anchor === "start" ? Math.max(x - half, 2) : x;
      root.append(svg("text", {x: at, y: y1 + 13, "text-anchor": anchor, "data-tick": "x"}, label));
    }
    const xl = this.getAttribute("x-label");
    const yl = this.getAttribute("y-label");
    if (xl) root.append(svg("text", {x: (x0 + x1) / 2, y: y1 + 26, "text-anchor": "middle"}, xl));
    if (yl) root.append(svg("text", {x: x0, y: y0 - 6}, yl));
  }

  /** A note instead of empty axes (`data-empty` on the element for pages and tests). */
  empty(root, w, h, message = "No data yet.") {
    this.dataset.empty = "true";
    root.append(svg("text", {x: w / 2, y: h / 2, "text-anchor": "middle", class: "empty"}, message));
  }
}

export class LinePlot extends Plot {
  set series(value) { this._series = value || []; this.draw(); }
  get series() { return this._series || []; }

  draw() {
    const W = this.plotWidth;
    // Only drawn series (with a finite point) get a legend entry.
    const series = this.series.map((s) => ({...s, points: (s.points || []).filter((p) => Number.isFinite(p[0]) && Number.isFinite(p[1]))}))
      .filter((s) => s.points.length);
    const named = series.length > 1 || series.some((s) => s.name);
    const legend = legendLayout(named ? series.map((s) => s.name || "") : [], W);
    const H = Number(this.getAttribute("height") || 220) + legend.rows * LEGEND_ROW;
    const root = this.frame(W, H);
    this.dataset.points = String(series.reduce((n, s) => n + s.points.length, 0));
    if (!series.length) { this.empty(root, W, H); return; }
    const all = series.flatMap((s) => s.points);
    const [xmin, xmax] = span(Math.min(...all.map((p) => p[0])), Math.max(...all.map((p) => p[0])));
    let [ymin, ymax] = [Math.min(...all.map((p) => p[1])), Math.max(...all.map((p) => p[1]))];
    if (this.hasAttribute("y-min")) ymin = Number(this.getAttribute("y-min"));
    if (this.hasAttribute("y-max")) ymax = Number(this.getAttribute("y-max"));
    [ymin, ymax] = span(ymin, ymax);
    const ys = ticks(ymin, ymax, 4);
    const box = {x0: this.leftMargin(ys.map(fmt), 48), x1: W - 8, y0: this.plotTop(legend.rows), y1: H - 30};
    box.sx = (x) => box.x0 + ((x - xmin) / (xmax - xmin)) * (box.x1 - box.x0);
    box.sy = (y) => box.y1 - ((y - ymin) / (ymax - ymin)) * (box.y1 - box.y0);
    this.axes(root, box, ticks(xmin, xmax, 5), ys);
    const colorOf = (i) => series[i].color || COLORS[i % COLORS.length];
    series.forEach((s, i) => {
      const d = s.points.map((p, k) => `${k ? "L" : "M"}${box.sx(p[0]).toFixed(1)},${box.sy(p[1]).toFixed(1)}`).join("");
      root.append(svg("path", {d, fill: "none", stroke: colorOf(i), "stroke-width": s.width || 1.8, "stroke-dasharray": s.dash || "none", "data-series": s.name}));
      // A path of one point draws nothing: a dot, so the series its legend names is visible.
      if (s.points.length === 1) {
        root.append(svg("circle", {cx: box.sx(s.points[0][0]), cy: box.sy(s.points[0][1]), r: 3.5, fill: colorOf(i), "data-series-dot": s.name}));
      }
    });
    this.legend(root, legend, colorOf);
  }
}

export class BarPlot extends Plot {
  set histogram(value) { this._hist = value; this._bars = null; this.draw(); }
  set bars(value) { this._bars = value; this._hist = null; this.draw(); }

  draw() {
    const W = this.plotWidth;
    const H = Number(this.getAttribute("height") || 180);
    const root = this.frame(W, H);
    let bars = this._bars;
    if (this._hist) {
      const {counts, edges} = this._hist;
      bars = counts.map((c, i) => ({label: fmt(edges[i]), value: c, lo: edges[i], hi: edges[i + 1]}));
    }
    const total = (bars || []).reduce((n, b) => n + b.value, 0);
    this.dataset.total = String(total);
    // All-zero counts are no data too: empty axes would look like a broken chart.
    if (!bars?.length || !total) { this.empty(root, W, H); return; }
    const top = Math.max(1, ...bars.map((b) => b.value));
    const counts = bars.every((b) => Number.isInteger(b.value));
    // Counts get whole-number ticks (no "0.5 demonstrations"), and the scale ends at the top
    // tick, at or above the tallest bar, so no bar rises past the last labelled value.
    let ys = counts && top < 4 ? [...Array(top + 1).keys()] : ticks(0, top, 4);
    if (counts) ys = ys.filter((t) => Number.isInteger(t));
    const step = ys.length > 1 ? ys[1] - ys[0] : 1;
    while (ys[ys.length - 1] < top) ys.push(+(ys[ys.length - 1] + step).toPrecision(12));
    const ymax = ys[ys.length - 1];
    const box = {x0: this.leftMargin(ys.map(fmt), 40), x1: W - 8, y0: 22, y1: H - 28};
    const bw = (box.x1 - box.x0) / bars.length;
    box.sx = (i) => box.x0 + (i + 0.5) * bw;
    box.sy = (y) => box.y1 - (y / ymax) * (box.y1 - box.y0);
    const every = Math.ceil(bars.length / 8);
    const xs = bars.map((_, i) => i).filter((i) => i % every === 0);
    this.axes(root, box, xs, ys, {xFormat: (i) => bars[i].label});
    bars.forEach((b, i) => {
      // At least 2 px wide (gaps only where bars are wide) and 2 px tall when not zero.
      const gap = bw >= 6 ? 2 : 0;
      const height = b.value ? Math.max(2, box.y1 - box.sy(b.value)) : 0;
      const rect = svg("rect", {x: box.x0 + i * bw + gap / 2, y: box.y1 - height, width: Math.max(2, bw - gap), height, fill: b.color || COLORS[0], "data-bar": b.value});
      rect.append(svg("title", {}, `${b.lo !== undefined ? `${fmt(b.lo)}–${fmt(b.hi)}` : b.label}: ${b.value}`));
      root.append(rect);
    });
  }
}

export class RangePlot extends Plot {
  set groups(value) { this._groups = value || []; this.draw(); }

  draw() {
    const W = this.plotWidth;
    const groups = (this._groups || []).filter((g) => g.items.length);
    const names = [...new Set(groups.flatMap((g) => g.items.map((it) => it.name)))];
    const legend = legendLayout(names, W);
    const H = Number(this.getAttribute("height") || 220) + legend.rows * LEGEND_ROW;
    const root = this.frame(W, H);
    if (!groups.length) { this.empty(root, W, H, "No results yet."); return; }
    const all = groups.flatMap((g) => g.items.flatMap((it) => [it.p25, it.p75, it.median])).filter(Number.isFinite);
    const [, ymax] = span(0, Math.max(0, ...all));
    const ys = ticks(0, ymax, 4);
    const box = {x0: this.leftMargin(ys.map(fmt), 40), x1: W - 8, y0: this.plotTop(legend.rows), y1: H - 30};
    const gw = (box.x1 - box.x0) / groups.length;
    box.sy = (y) => box.y1 - (y / ymax) * (box.y1 - box.y0);
    box.sx = (i) => box.x0 + (i + 0.5) * gw;
    this.axes(root, box, groups.map((_, i) => i), ys, {xFormat: (i) => groups[i].label});
    groups.forEach((g, gi) => {
      const bw = (gw * 0.8) / names.length;
      g.items.forEach((it) => {
        const k = names.indexOf(it.name);
        const x = box.x0 + gi * gw + gw * 0.1 + k * bw;
        const y = box.sy(it.median);
        const color = COLORS[k % COLORS.length];
        const bar = svg("rect", {x: x + 1, y, width: Math.max(1, bw - 2), height: box.y1 - y, fill: color, opacity: 0.85});
        bar.append(svg("title", {}, `${it.name}: median ${fmt(it.median)} (25th ${fmt(it.p25)}, 75th ${fmt(it.p75)})`));
        root.append(bar);
        const cx = x + bw / 2;
        root.append(svg("line", {x1: cx, x2: cx, y1: box.sy(it.p25), y2: box.sy(it.p75), stroke: "#1d2330", "stroke-width": 1.5}));
        for (const v of [it.p25, it.p75]) {
          root.append(svg("line", {x1: cx - 4, x2: cx + 4, y1: box.sy(v), y2: box.sy(v), stroke: "#1d2330"}));
        }
      });
    });
    this.legend(root, legend, (k) => COLORS[k % COLORS.length], {bar: true});
  }
}

export class HeatMap extends HTMLElement {
  set grid(value) { this._grid = value; this.draw(); }

  connectedCallback() { this.draw(); }

  draw() {
    this.replaceChildren();
    const grid = this._grid;
    if (!grid?.length) return;
    const rows = grid.length;
    const cols = grid[0].length;
    const canvas = document.createElement("canvas");
    canvas.width = cols;
    canvas.height = rows;
    const ctx = canvas.getContext("2d");
    const image = ctx.createImageData(cols, rows);
    const max = Math.max(1, ...grid.flat());
    for (let r = 0; r < rows; r++) {
      for (let c = 0; c < cols; c++) {
        const t = grid[r][c] ? Math.log1p(grid[r][c]) / Math.log1p(max) : 0;
        const [R, G, B] = grid[r][c] ? ramp(t) : [245, 246, 249];
        const o = (r * cols + c) * 4;
        image.data.set([R, G, B, 255], o);
      }
    }
    ctx.putImageData(image, 0, 0);
    canvas.setAttribute("role", "img");
    canvas.setAttribute("aria-label", this.getAttribute("title") || "heat map");
    const caption = document.createElement("div");
    caption.className = "small muted";
    caption.textContent = this.getAttribute("title") || "";
    this.append(canvas, caption);
  }
}

/** A perceptual blue-yellow ramp, t in [0, 1]. */
function ramp(t) {
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const x = Math.min(0.9999, Math.max(0, t)) * (stops.length - 1);
  const i = Math.floor(x);
  const f = x - i;
  return stops[i].map((v, k) => Math.round(v + (stops[i + 1][k] - v) * f));
}

customElements.define("line-plot", LinePlot);
customElements.define("bar-plot", BarPlot);
customElements.define("range-plot", RangePlot);
customElements.define("heat-map", HeatMap);

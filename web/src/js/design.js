// The controller panel: epsilon/rho form (PUT /api/controller), the design report of
// GET /api/design, and the Bode plot of H_xihat_xi on a logarithmic frequency axis.

/* global uPlot */

import { ApiError, getJson, putJson } from "./api.js";

const BODE_HEIGHT_PX = 150;

/** A number, a boolean, a string or a (nested) list of numbers as text; 1x1 lists unwrap. */
export function formatValue(v, digits = 5) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return formatNumber(v, digits);
  if (typeof v === "boolean") return v ? "yes" : "no";
  if (typeof v === "string") return v;
  if (Array.isArray(v)) {
    if (v.length === 1) return formatValue(v[0], digits);
    return `[${v.map((x) => formatValue(x, digits)).join(", ")}]`;
  }
  return JSON.stringify(v);
}

/** A list of complex numbers given as [re, im] pairs (python-control eigenvalues, poles). */
export function formatComplexList(list, digits = 4) {
  if (!Array.isArray(list)) return "–";
  if (list.length === 0) return "none";
  return list
    .map((z) => {
      if (!Array.isArray(z)) return formatValue(z, digits);
      const [re, im] = z;
      if (Math.abs(im) < 1e-9 * Math.max(1, Math.abs(re))) return formatNumber(re, digits);
      return `${formatNumber(re, digits)} ${im < 0 ? "−" : "+"} ${formatNumber(Math.abs(im), digits)}j`;
    })
    .join(", ");
}

function formatNumber(x, digits) {
  if (!Number.isFinite(x)) return String(x);
  const a = Math.abs(x);
  if (a < 1e-9) return "0"; // round-off of an exact zero (an integrator pole at 1e-14)
  if (a >= 1e5 || a < 1e-3) return x.toExponential(digits - 1);
  return Number(x.toPrecision(digits)).toString();
}

/** Coefficients (highest power first) evaluated at s = j w: returns [re, im]. */
function polyvalJw(coeffs, w) {
  let re = 0;
  let im = 0;
  for (const c of coeffs) {
    // (re + j im) * (j w) + c
    const nre = -im * w + c;
    const nim = re * w;
    re = nre;
    im = nim;
  }
  return [re, im];
}

/** First row/column of a python-control style num/den (nested lists for MIMO). */
function siso(poly) {
  let p = poly;
  while (Array.isArray(p) && Array.isArray(p[0])) p = p[0];
  return Array.isArray(p) ? p.map(Number) : null;
}

/** Frequency response of num/den at log-spaced w (used when the server sends no bode block). */
export function bodeFromTf(num, den, wMin = 0.1, wMax = 1e4, n = 400) {
  const w = [];
  const magDb = [];
  const phaseDeg = [];
  let prevPhase = null;
  for (let i = 0; i < n; i++) {
    const wi = wMin * (wMax / wMin) ** (i / (n - 1));
    const [nr, ni] = polyvalJw(num, wi);
    const [dr, di] = polyvalJw(den, wi);
    const d2 = dr * dr + di * di;
    const hr = (nr * dr + ni * di) / d2;
    const hi = (ni * dr - nr * di) / d2;
    let ph = (Math.atan2(hi, hr) * 180) / Math.PI;
    if (prevPhase !== null) ph -= 360 * Math.round((ph - prevPhase) / 360); // unwrap
    prevPhase = ph;
    w.push(wi);
    magDb.push(10 * Math.log10(hr * hr + hi * hi));
    phaseDeg.push(ph);
  }
  return { w_rad_s: w, mag_db: magDb, phase_deg: phaseDeg };
}

function bodeOf(report) {
  // The report's block: {"transfer", "frequency_rad_s", "magnitude_db", "phase_deg"}.
  const b = report.bode;
  if (b && Array.isArray(b.frequency_rad_s) && Array.isArray(b.magnitude_db) && Array.isArray(b.phase_deg)) {
    return { bode: { w_rad_s: b.frequency_rad_s, mag_db: b.magnitude_db, phase_deg: b.phase_deg }, computed: false };
  }
  const h = report.H_xihat_xi;
  const num = h && siso(h.num);
  const den = h && siso(h.den);
  if (!num || !den) return null;
  return { bode: bodeFromTf(num, den), computed: true };
}

function makeBodePlot(el, label, unit, color) {
  const opts = {
    width: Math.max(el.clientWidth, 200),
    height: BODE_HEIGHT_PX,
    cursor: { sync: { key: "myohand-bode" }, drag: { x: false, y: false } },
    scales: { x: { time: false, distr: 3, log: 10 } },
    axes: [
      { label: "w (rad/s)", labelSize: 16, size: 36 },
      { label: unit, labelSize: 16, size: 60 },
    ],
    series: [
      { label: "w (rad/s)", value: (_u, v) => (v == null ? "–" : formatNumber(v, 4)) },
      { label, stroke: color, width: 2, value: (_u, v) => (v == null ? "–" : v.toFixed(2)) },
    ],
  };
  const plot = new uPlot(opts, [[], []], el);
  new ResizeObserver(() => {
    const w = Math.max(el.clientWidth, 200);
    if (w !== plot.width) plot.setSize({ width: w, height: BODE_HEIGHT_PX });
  }).observe(el);
  return plot;
}

export class ControllerPanel {
  constructor() {
    this.form = document.getElementById("controller-form");
    this.eps = document.getElementById("ctl-epsilon");
    this.rho = document.getElementById("ctl-rho");
    this.msg = document.getElementById("controller-msg");
    this.reportEl = document.getElementById("design-report");
    this.magPlot = makeBodePlot(document.getElementById("chart-bode-mag"), "|H| (dB)", "dB", "#1f6feb");
    this.phasePlot = makeBodePlot(document.getElementById("chart-bode-phase"), "phase (deg)", "deg", "#d4731c");
    this.form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.apply();
    });
  }

  setMessage(text, kind) {
    this.msg.textContent = text;
    this.msg.className = `form-msg ${kind ?? ""}`;
  }

  async load() {
    try {
      const report = await getJson("/api/design");
      this.show(report, { fillForm: true });
    } catch (err) {
      this.setMessage(`Design report unavailable: ${err.message}`, "error");
    }
  }

  async apply() {
    const epsilon = Number(this.eps.value);
    const rho = Number(this.rho.value);
    if (this.eps.value.trim() === "" || !Number.isFinite(epsilon) || epsilon <= 0) {
      this.setMessage("epsilon must be a number > 0", "error");
      this.eps.focus();
      return;
    }
    if (this.rho.value.trim() === "" || !Number.isFinite(rho) || rho <= 0) {
      this.setMessage("rho must be a number > 0", "error");
      this.rho.focus();
      return;
    }
    this.setMessage("Applying…");
    try {
      const answer = await putJson("/api/controller", { epsilon, rho });
      // The PUT may answer the new report; read it back either way so the panel is the truth.
      const report = answer && answer.F_eps !== undefined ? answer : await getJson("/api/design");
      this.show(report, { fillForm: true });
      this.setMessage(`Applied: epsilon = ${formatValue(report.epsilon)}, rho = ${formatValue(report.rho)}`, "ok");
    } catch (err) {
      const reason = err instanceof ApiError && err.status === 422 ? `Refused: ${err.message}` : err.message;
      this.setMessage(reason, "error");
    }
  }

  show(report, { fillForm }) {
    if (fillForm) {
      if (typeof report.epsilon === "number") this.eps.value = String(report.epsilon);
      if (typeof report.rho === "number") this.rho.value = String(report.rho);
    }
    const rows = [
      ["epsilon", formatValue(report.epsilon)],
      ["rho", `${formatValue(report.rho)} s`],
    ];
    if (report.relative_degrees) rows.push(["relative degrees", formatValue(report.relative_degrees)]);
    rows.push(["F_eps (eq. 4)", formatValue(report.F_eps)], ["A_f = A + B F_eps", `${formatValue(report.A_f)} 1/s`]);
    if (report.Q && typeof report.Q === "object") {
      const q = report.Q;
      rows.push(["Q (A, B, C, D)", ["A", "B", "C", "D"].map((k) => formatValue(q[k])).join(" · "), report.inverse_note]);
    }
    if ("eq36_printed_D" in report || "eq36_corrected_D" in report) {
      rows.push([
        "eq. 36 feed-through D",
        `printed ${formatValue(report.eq36_printed_D)} (wrong) · from the model ${formatValue(report.eq36_corrected_D)} (used)`,
        report.eq36_note,
      ]);
    }
    const h = report.H_xihat_xi;
    if (h) rows.push(["H_xihat_xi(s)", `(${formatValue(h.num)}) / (${formatValue(h.den)})`]);
    if (report.poles && typeof report.poles === "object") {
      for (const [name, list] of Object.entries(report.poles)) rows.push([`poles: ${name}`, formatComplexList(list)]);
    }
    for (const [key, label] of [["eigenvalues_Ae11", "eig A_e11"], ["eigenvalues_Ae22", "eig A_e22"], ["eigenvalues_Ae", "eig A_e"]]) {
      if (key in report) rows.push([label, formatComplexList(report[key])]);
    }
    const stable = report.stable === true ? "yes" : report.stable === false ? "NO" : "–";
    const asym = typeof report.asymptotically_stable === "boolean"
      ? ` (asymptotically: ${report.asymptotically_stable ? "yes" : "no"}${Number.isInteger(report.integrator_modes) ? `, ${report.integrator_modes} integrator mode(s)` : ""})`
      : "";
    rows.push(["stable", stable + asym, report.stability_note]);
    if (Array.isArray(report.contact_stability) && report.contact_stability.length) {
      const text = report.contact_stability
        .map((c) => `K = ${formatValue(c.stiffness_nmm_per_rad)}: max Re ${formatValue(c.max_real_eigenvalue, 3)}${c.stable ? "" : " UNSTABLE"}`)
        .join("; ");
      rows.push(["with a contact spring K (N·mm/rad)", text, report.contact_note]);
    }
    if ("loop_gain_hinf" in report) {
      rows.push(["loop gain ‖·‖∞ (eq. 30)", formatValue(report.loop_gain_hinf), report.loop_gain_note]);
    }
    const table = document.createElement("table");
    for (const [name, value, note] of rows) {
      const tr = table.insertRow();
      const th = document.createElement("th");
      th.scope = "row";
      th.textContent = name;
      tr.append(th);
      const td = tr.insertCell();
      td.textContent = value;
      if (note) {
        const details = document.createElement("details");
        const summary = document.createElement("summary");
        summary.textContent = "why";
        const n = document.createElement("p");
        n.className = "note";
        n.textContent = note;
        details.append(summary, n);
        td.append(details);
      }
      if (name === "stable") td.classList.add(report.stable ? "ok" : "error");
    }
    this.reportEl.replaceChildren(table);
    this.reportEl.dataset.stable = String(report.stable);

    const bode = bodeOf(report);
    if (bode) {
      const { w_rad_s: w, mag_db: mag, phase_deg: phase } = bode.bode;
      this.magPlot.setData([w, mag]);
      this.phasePlot.setData([w, phase]);
      this.magPlot.root.dataset.points = String(w.length);
      this.magPlot.root.dataset.source = bode.computed ? "num/den" : "server";
    }
  }
}

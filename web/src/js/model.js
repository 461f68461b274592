// The hand-model panel: calibration on the free hand (POST /api/model/identify, progress from
// GET /api/model/identification, cancel with DELETE), the fit (identified vs model, R², the
// measured-vs-model plot), apply (POST /api/model/apply), and the estimate's trust: the badge
// with its reasons, and the trust band drawn around −xi_hat on the grip chart.
//
// The band at each sample is controller.identify.trust.band with the belief's terms from the
// status frame's `trust`: bias = ΔK·θ + ΔD·θ' − f_c·sign(θ') (moving), half-width
// 2 (se_K |θ| + se_D |θ'|) + (f_c when still, else 2 se_f) + rho |xi_hat'| (the lag).

/* global uPlot */

import { ApiError, deleteJson, getJson, postJson } from "./api.js";

const $ = (id) => document.getElementById(id);
const POLL_MS = 250;
const FIT_HEIGHT_PX = 140;
// Time constant of the page's speed estimate for the band (samples arrive every ~5 ms).
const SPEED_TAU_S = 0.04;

const LEVEL_BADGE = { good: "badge-ok", degraded: "badge-warn", "do-not-trust": "badge-bad" };

function cssVar(name) {
  return getComputedStyle(document.documentElement).getPropertyValue(name).trim();
}

function num(v, digits = 4) {
  return Number.isFinite(v) ? Number(v.toPrecision(digits)).toString() : "–";
}

export class ModelPanel {
  constructor() {
    this.trust = null; // the newest status frame's trust
    this.prev = null; // previous annotated sample {t, theta, xi}
    this.speed = 0;
    this.xiRate = 0;
    this.polling = null;
    this.plots = null;
    this.lastPlotKey = null;
    $("model-identify").addEventListener("click", () => this.identify());
    $("model-cancel").addEventListener("click", () => this.cancel());
    $("model-apply").addEventListener("click", () => this.apply());
  }

  async start() {
    try {
      const doc = await getJson("/api/model");
      this.showTrust(doc.trust);
      this.showModel(doc.model);
      const ident = await getJson("/api/model/identification");
      this.showIdentification(ident);
      if (ident.state === "running") this.poll();
    } catch {
      // An older server without /api/model: the panel stays empty.
    }
  }

  setMessage(text, kind) {
    const el = $("model-msg");
    el.textContent = text;
    el.className = `form-msg ${kind ?? ""}`;
  }

  // ---- calibration -----------------------------------------------------------------------

  async identify() {
    if (!$("model-confirm-free").checked) {
      this.setMessage("Confirm first that the hand holds no object.", "error");
      return;
    }
    const duration = Number($("model-duration").value);
    this.setMessage("Starting the calibration…");
    try {
      const ident = await postJson("/api/model/identify", { confirm_free: true, duration_s: duration });
      this.showIdentification(ident);
      this.setMessage("Calibrating: the hand is driven by the excitation (e-stop stays live).");
      this.poll();
    } catch (err) {
      this.setMessage(err instanceof ApiError ? err.message : String(err), "error");
    }
  }

  async cancel() {
    try {
      this.showIdentification(await deleteJson("/api/model/identification"));
    } catch (err) {
      this.setMessage(err.message, "error");
    }
  }

  async apply() {
    this.setMessage("Re-designing for the identified model…");
    try {
      const answer = await postJson("/api/model/apply", undefined, { timeoutMs: 15000 });
      this.showModel(answer.model);
      this.setMessage("Applied: the controller is designed for the identified model.", "ok");
    } catch (err) {
      this.setMessage(err.message, "error");
    }
  }

  poll() {
    if (this.polling) return;
    const tick = async () => {
      let ident;
      try {
        ident = await getJson("/api/model/identification");
      } catch {
        ident = null;
      }
      if (ident) this.showIdentification(ident);
      if (ident && ident.state === "running") {
        this.polling = setTimeout(tick, POLL_MS);
      } else {
        this.polling = null;
        if (ident && ident.state === "done") this.setMessage("Identified: compare, then apply.", "ok");
        if (ident && ident.state !== "done") this.setMessage(`Calibration ${ident.state}: ${ident.reason ?? ""}`, "error");
      }
    };
    this.polling = setTimeout(tick, POLL_MS);
  }

  showIdentification(ident) {
    const state = ident?.state ?? "none";
    const running = state === "running";
    $("model-state").textContent = state;
    $("model-progress").value = Number(ident?.progress) || 0;
    $("model-progress").hidden = !running;
    $("model-cancel").hidden = !running;
    $("model-identify").disabled = running;
    const fit = ident?.fit;
    $("model-apply").disabled = !(state === "done" && fit);
    $("model-fit").hidden = !fit;
    if (!fit) return;
    const m = ident.model_at_start;
    $("fit-spring-model").textContent = num(m.spring_nmm_per_rad);
    $("fit-spring").textContent = `${num(fit.spring_nmm_per_rad)} ± ${num(fit.spring_se, 2)}`;
    $("fit-spring-ratio").textContent = num(fit.spring_ratio);
    $("fit-damping-model").textContent = num(m.damping_nmms_per_rad);
    $("fit-damping").textContent = `${num(fit.damping_nmms_per_rad)} ± ${num(fit.damping_se, 2)}`;
    $("fit-damping-ratio").textContent = num(fit.damping_ratio);
    $("fit-coulomb").textContent = fit.coulomb_used ? `${num(fit.coulomb_nmm)} ± ${num(fit.coulomb_se, 2)}` : "not needed";
    $("fit-quality").textContent =
      `R² ${num(fit.r2, 6)} · residual ${num(fit.residual_rms_nmm, 3)} N·mm RMS · ${fit.n_samples} samples`;
    if (ident.plot) this.drawFit(ident.plot, ident.started_wall_s);
  }

  showModel(model) {
    if (!model) return;
    $("model-source").textContent = model.source;
    $("model-in-use").textContent =
      `2kr² ${num(model.spring_nmm_per_rad)} N·mm/rad · 2cr² ${num(model.damping_nmms_per_rad)} N·mm·s/rad`;
  }

  drawFit(plot, key) {
    if (this.lastPlotKey === key && this.plots) return;
    this.lastPlotKey = key;
    const specs = [
      ["model-fit-angle", "theta (rad)", [["measured", plot.theta_rad, "--ink"], ["model", plot.theta_model_rad, "--estimate"]]],
      ["model-fit-torque", "torque (N·mm)", [["applied", plot.torque_nmm, "--bad"], ["model", plot.torque_model_nmm, "--estimate"]]],
    ];
    if (this.plots) for (const p of this.plots) p.destroy();
    this.plots = specs.map(([id, label, series]) => {
      const el = $(id);
      el.replaceChildren();
      const opts = {
        width: Math.max(el.clientWidth, 240),
        height: FIT_HEIGHT_PX,
        scales: { x: { time: false } },
        axes: [{ label: "t (s)", size: 30 }, { label, size: 50 }],
        series: [
          { label: "t" },
          ...series.map(([name, , color], i) => ({ label: name, stroke: cssVar(color), width: 1.5, dash: i ? [5, 4] : undefined })),
        ],
      };
      return new uPlot(opts, [plot.t_s, ...series.map(([, data]) => data)], el);
    });
  }

  // ---- trust -------------------------------------------------------------------------------

  /** The `trust` block of a status frame (or of /api/model). */
  showTrust(trust) {
    if (!trust || typeof trust !== "object") return;
    this.trust = trust;
    const level = trust.level ?? "unknown";
    const badge = $("trust-level");
    badge.textContent = level;
    badge.className = `badge ${LEVEL_BADGE[level] ?? ""}`;
    badge.dataset.level = level;
    const list = $("trust-reasons");
    const reasons = Array.isArray(trust.reasons) ? trust.reasons : [];
    list.replaceChildren(
      ...reasons.map((r) => {
        const li = document.createElement("li");
        li.textContent = r.text;
        li.dataset.code = r.code;
        return li;
      }),
    );
    $("trust-reason").textContent = trust.calibrating
      ? "Calibrating: the excitation drives the hand, the controller is off it."
      : reasons.length
        ? ""
        : (trust.reason ?? "");
    $("trust-band").textContent = Number.isFinite(trust.band_low_nmm)
      ? `true grip in [${num(trust.band_low_nmm, 3)}, ${num(trust.band_high_nmm, 3)}] N·mm`
      : "–";
  }

  /** Add the band columns to a sample (before it enters the chart ring). */
  annotate(s) {
    const t = this.trust;
    if (this.prev && s.t_s > this.prev.t) {
      const dt = s.t_s - this.prev.t;
      const raw = (s.theta_rad - this.prev.theta) / dt;
      const a = Math.min(1, dt / SPEED_TAU_S);
      this.speed += a * (raw - this.speed);
      this.xiRate += a * ((s.xi_hat_nmm - this.prev.xi) / dt - this.xiRate);
    }
    this.prev = { t: s.t_s, theta: s.theta_rad, xi: s.xi_hat_nmm };
    if (!t || !Number.isFinite(t.spring_delta_nmm_per_rad)) {
      s.trust_band_low_nmm = NaN;
      s.trust_band_high_nmm = NaN;
      return;
    }
    const theta = s.theta_rad;
    const v = this.speed;
    const still = Math.abs(v) < (t.still_speed_rad_s ?? 0.02);
    let bias = t.spring_delta_nmm_per_rad * theta + t.damping_delta_nmms_per_rad * v;
    if (!still) bias -= Math.sign(v) * (t.coulomb_nmm ?? 0);
    let half = 2 * ((t.spring_se ?? 0) * Math.abs(theta) + (t.damping_se ?? 0) * Math.abs(v));
    half += still ? (t.coulomb_nmm ?? 0) : 2 * (t.coulomb_se ?? 0);
    half += (t.lag_s ?? 0) * Math.abs(this.xiRate);
    const grip = -s.xi_hat_nmm + bias;
    s.trust_band_low_nmm = grip - half;
    s.trust_band_high_nmm = grip + half;
  }
}

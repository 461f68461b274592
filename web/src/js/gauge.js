// The bio-feedback gauge (discrete vibrotactile steps over a continuous bar) and the optional
// tone. The continuous level is the loop's `feedback_level` column (|xi_hat| / full scale,
// 0..1). The discrete step is what the loop sends to the vibrotactile motor; telemetry does not
// carry it, so the page runs the same quantiser (controller/core/feedback.py) over every
// sample it receives, with the parameters the server reports.

/** The loop's step quantiser: nearest step with hysteresis around each boundary. */
export class StepQuantiser {
  constructor(nSteps, hysteresis) {
    this.n = nSteps;
    this.h = hysteresis;
    this.k = 0;
  }

  step(level) {
    const v = Number.isFinite(level) ? level : 0;
    const { n, h } = this;
    while (this.k < n && v > (this.k + 0.5) / n + h) this.k += 1;
    while (this.k > 0 && v < (this.k - 0.5) / n - h) this.k -= 1;
    return this.k;
  }
}

export class FeedbackGauge {
  constructor() {
    this.el = document.getElementById("gauge");
    this.fill = document.getElementById("gauge-fill");
    this.stepsEl = document.getElementById("gauge-steps");
    this.stepText = document.getElementById("feedback-step");
    this.stepsMaxText = document.getElementById("feedback-steps-max");
    this.contText = document.getElementById("feedback-cont");
    this.fullScaleText = document.getElementById("feedback-full-scale");
    this.quantiser = null;
    this.lastStep = undefined;
    this.lastLevelPct = undefined;
  }

  /** The feedback map's parameters as the server reports them (FeedbackParams). */
  configure({ n_steps: nSteps, hysteresis, full_scale_nmm: fullScaleNmm }) {
    const h = Number(hysteresis);
    const validSteps = Number.isInteger(nSteps) && nSteps > 0 && Number.isFinite(h) && h >= 0;
    if (validSteps && (!this.quantiser || this.quantiser.n !== nSteps || this.quantiser.h !== h)) {
      this.quantiser = new StepQuantiser(nSteps, h);
      this.stepsEl.replaceChildren(
        ...Array.from({ length: nSteps }, (_, i) => {
          const d = document.createElement("div");
          d.className = "gauge-step";
          d.dataset.step = String(i + 1);
          return d;
        }),
      );
      this.stepsMaxText.textContent = String(nSteps);
      this.lastStep = undefined;
    }
    if (Number.isFinite(fullScaleNmm) && fullScaleNmm > 0) {
      this.fullScaleText.textContent = fullScaleNmm.toFixed(0);
    }
  }

  /** Feed every received sample's level through the quantiser (cheap; no DOM). */
  track(level) {
    return this.quantiser ? this.quantiser.step(level) : null;
  }

  /** Show a level (0..1) and its step (null: unknown); DOM writes only on change. */
  update(level, step) {
    const s = Number.isInteger(step) ? step : null;
    if (s !== this.lastStep) {
      this.lastStep = s;
      this.stepText.textContent = s === null ? "–" : String(s);
      for (const d of this.stepsEl.children) d.classList.toggle("on", s !== null && Number(d.dataset.step) <= s);
      this.el.dataset.step = s === null ? "" : String(s);
    }
    const pct = Number.isFinite(level) ? Math.round(Math.min(Math.max(level, 0), 1) * 1000) / 10 : null;
    if (pct !== this.lastLevelPct) {
      this.lastLevelPct = pct;
      this.fill.style.height = `${pct ?? 0}%`;
      this.contText.textContent = pct === null ? "–" : `${pct.toFixed(1)} %`;
      this.el.setAttribute("aria-valuenow", pct === null ? "0" : (pct / 100).toFixed(3));
    }
    const text = pct === null ? "no data" : `${s === null ? "" : `step ${s}, `}${pct.toFixed(0)} percent`;
    if (text !== this.el.getAttribute("aria-valuetext")) this.el.setAttribute("aria-valuetext", text);
  }
}

/** A sine tone whose pitch and loudness follow the level; silent until switched on. */
export class FeedbackTone {
  static PITCH_LOW_HZ = 220;
  static PITCH_HIGH_HZ = 880;
  static SMOOTHING_S = 0.03;

  constructor() {
    this.ctx = null;
    this.osc = null;
    this.gain = null;
    this.on = false;
    this.volume = 0.3;
    this.level = 0;
  }

  /** Switch on or off (must be called from a user gesture the first time: autoplay policy). */
  setOn(on) {
    this.on = on;
    if (on && !this.ctx) {
      const Ctx = window.AudioContext || window.webkitAudioContext;
      this.ctx = new Ctx();
      this.osc = this.ctx.createOscillator();
      this.gain = this.ctx.createGain();
      this.osc.type = "sine";
      this.gain.gain.value = 0;
      this.osc.connect(this.gain).connect(this.ctx.destination);
      this.osc.start();
    }
    if (this.ctx) {
      if (on) this.ctx.resume();
      this.apply();
      if (!on) this.ctx.suspend();
    }
  }

  setVolume(v) {
    this.volume = v;
    this.apply();
  }

  setLevel(level) {
    this.level = Number.isFinite(level) ? Math.min(Math.max(level, 0), 1) : 0;
    if (this.on) this.apply();
  }

  apply() {
    if (!this.ctx) return;
    const t = this.ctx.currentTime;
    const { PITCH_LOW_HZ, PITCH_HIGH_HZ, SMOOTHING_S } = FeedbackTone;
    // Equal steps in level are equal musical intervals: pitch is exponential in the level.
    const hz = PITCH_LOW_HZ * (PITCH_HIGH_HZ / PITCH_LOW_HZ) ** this.level;
    const amp = this.on ? this.volume * (0.15 + 0.85 * this.level) * 0.25 : 0;
    this.osc.frequency.setTargetAtTime(hz, t, SMOOTHING_S);
    this.gain.gain.setTargetAtTime(amp, t, SMOOTHING_S);
  }
}

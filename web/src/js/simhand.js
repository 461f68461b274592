// The simulated-hand panel: the grasped object (PUT /api/object) and the true plant's
// mismatch against the model (PUT /api/plant). Each form reports the server's answer inline.

import { putJson } from "./api.js";

function numberField(form, name, optional) {
  const input = form.elements.namedItem(name);
  const raw = input.value.trim();
  if (optional && raw === "") return null;
  const v = Number(raw);
  if (raw === "" || !Number.isFinite(v)) {
    throw new Error(`${name} must be a number`);
  }
  return v;
}

function fill(form, values) {
  if (!values || typeof values !== "object") return;
  for (const [k, v] of Object.entries(values)) {
    const input = form.elements.namedItem(k);
    if (input && (typeof v === "number" || typeof v === "string")) input.value = String(v);
  }
}

class JsonForm {
  constructor(formId, msgId, path, fields) {
    this.form = document.getElementById(formId);
    this.msg = document.getElementById(msgId);
    this.path = path;
    this.fields = fields; // [name, "number" | "optional" (empty: null) | "text"]
    this.form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.submit();
    });
  }

  setMessage(text, kind) {
    this.msg.textContent = text;
    this.msg.className = `form-msg ${kind ?? ""}`;
  }

  async submit() {
    let body;
    try {
      body = Object.fromEntries(
        this.fields.map(([name, kind]) => [
          name,
          kind === "text" ? this.form.elements.namedItem(name).value : numberField(this.form, name, kind === "optional"),
        ]),
      );
    } catch (err) {
      this.setMessage(err.message, "error");
      return;
    }
    this.setMessage("Applying…");
    try {
      const answer = await putJson(this.path, body);
      fill(this.form, answer);
      this.setMessage("Applied.", "ok");
    } catch (err) {
      this.setMessage(`Refused: ${err.message}`, "error");
    }
  }
}

export class SimHandPanel {
  constructor() {
    this.object = new JsonForm("object-form", "object-msg", "/api/object", [
      ["kind", "text"],
      ["contact_rad", "number"],
      ["stiffness_nmm_per_rad", "optional"],
      ["damping_nmms_per_rad", "number"],
    ]);
    this.plant = new JsonForm("plant-form", "plant-msg", "/api/plant", [
      ["k_scale", "number"],
      ["c_scale", "number"],
    ]);
    this.notice = document.getElementById("sim-unavailable");
  }

  /** Fill the forms with the server's current values (from /api/state or /api/config). */
  show({ object, plant, simulated }) {
    fill(this.object.form, object);
    fill(this.plant.form, plant);
    if (typeof simulated === "boolean") {
      this.notice.hidden = simulated;
      for (const f of [this.object.form, this.plant.form]) {
        for (const el of f.elements) el.disabled = !simulated;
      }
    }
  }
}

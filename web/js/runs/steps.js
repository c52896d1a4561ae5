// The step metrics stored with a run (GET /api/runs/{id} `step_metrics`,
// pam_control/stepmetrics.py's run_steps): one row per reference step and per load step.

import { el, fix } from "./format.js";

const HEADS = ["t (s)", "step", "rise s", "overshoot %", "settling s", "e_ss ° / recovery s", "peak °"];

/** A table of the run's steps, or null when it has none. */
export function stepsTable(run) {
  const steps = Array.isArray(run.step_metrics) ? run.step_metrics : [];
  if (!steps.length) return null;
  const table = el("table", { class: "steps-table", id: `steps-${run.id}` });
  table.append(el("caption", { text: "Steps (stored with the run)" }));
  table.append(el("thead", {}, el("tr", {}, ...HEADS.map((h) => el("th", { scope: "col", text: h })))));
  const tb = el("tbody");
  const f = (v, d) => (v === null || v === undefined ? "never" : fix(v, d));
  for (const s of steps) {
    const ref = s.kind === "reference";
    const what = ref
      ? `ref ${fix(s.r_initial, 1)}→${fix(s.r_final, 1)}°`
      : `load ${fix(s.previous_kg, 1)}→${fix(s.mass_kg, 1)} kg`;
    tb.append(
      el(
        "tr",
        { "data-kind": s.kind, "data-k": s.k },
        el("td", { text: fix(s.t_s, 3) }),
        el("td", { text: what }),
        el("td", { text: ref ? f(s.rise_time_s, 3) : "" }),
        el("td", { text: ref ? f(s.overshoot_pct, 1) : "" }),
        el("td", { text: ref ? f(s.settling_time_s, 3) : "" }),
        el("td", {
          text: ref ? f(s.steady_state_error, 3) : `${f(s.recovery_time_s, 3)} (±${fix(s.band_deg, 2)}°)`,
        }),
        el("td", { text: ref ? f(s.peak, 2) : f(s.peak_dev_deg, 2) }),
      ),
    );
  }
  table.append(tb);
  return table;
}

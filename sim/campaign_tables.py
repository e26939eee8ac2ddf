"""The README's campaign tables, generated from committed campaign summaries (the JSON of
``servoplan campaign --json``), so no number in them is typed by hand; the tests compare
each README block with these functions' output."""

from __future__ import annotations

from typing import Any

from sim.certificate_audit import CERTIFICATE
from sim.episode import VIOLATION_COLUMNS


def _num(x: Any, fmt: str) -> str:
    return "–" if x is None else f"{x:{fmt}}"


def _endings(reasons: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: (-kv[1], kv[0])))


def safety_row(cell: str, name: str, s: dict[str, Any]) -> str:
    """One controller of one summary: success, violations per kind (``certificate`` is "–"
    for a controller that gave no certificate, or a summary from before the audit),
    smallest clearance, the largest executed velocity and tracking error against their
    limits, the median steps (time) over the successes, and how the episodes ended."""
    v = s["violations"]
    certified = s.get("certified_answers")
    kinds = [str(v[k]) if k in v and (k != CERTIFICATE or certified) else "–" for k in VIOLATION_COLUMNS]
    clear = "–" if s.get("min_clearance_m") is None else f"{1000 * s['min_clearance_m']:.1f} mm"
    steps = "–" if s.get("median_steps_to_converge") is None else f"{s['median_steps_to_converge']:.0f} ({s['median_time_to_converge_s']:.1f} s)"
    return (f"| {cell} | {name} | {s['successes']}/{s['episodes']} | {' / '.join(kinds)} | {clear} | {_num(s.get('max_velocity_ratio'), '.3f')} | "
            f"{_num(s.get('max_tracking_ratio'), '.2f')} | {steps} | {_endings(s.get('reasons', {}))} |")


def safety_table(summaries: list[dict[str, Any]]) -> str:
    """The README's safety table (Markdown): one line per controller of each summary."""
    lines = ["| cell | controller | success (converged, no violation) | violations joint / velocity / fov / collision / certificate | smallest clearance | "
             "max executed \\|q̇\\| / limit | max tracking error / tolerance | median steps (time), successes | endings |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for summary in summaries:
        for name, s in summary["controllers"].items():
            lines.append(safety_row(summary["cell"], name, s))
    return "\n".join(lines)


def _convergence_cell(s: dict[str, Any] | None) -> str:
    """One controller's entry. A summary written before ``median_steps_converged`` existed
    still gives it exactly when every converged episode was a success (then the two medians
    are over the same episodes); otherwise the entry says it is not in that summary."""
    if s is None:
        return "–"
    conv = s.get("converged", s.get("reasons", {}).get("converged", 0))
    if "median_steps_converged" in s:
        med, sec = s["median_steps_converged"], s["median_time_converged_s"]
    elif conv == s["successes"]:
        med, sec = s["median_steps_to_converge"], s["median_time_to_converge_s"]
    else:
        med = sec = "absent"
    if med == "absent":
        steps = "not in this summary"
    elif med is None:
        steps = "never converged"
    else:
        steps = f"{med:.0f} ({sec:.1f} s)"
    return f"{steps}; {conv}/{s['episodes']} converged, {sum(s['violations'].values())} violations"


def convergence_table(rows: list[tuple[str, str, dict[str, Any], dict[str, Any] | None]]) -> str:
    """The README's convergence table (Markdown) from campaign summaries: one line per
    (cell, controller label, summary of the paper's weights, summary of the ``fast``
    tuning or None): median steps (time) to converge over the converged episodes
    (``median_steps_converged``, violations or not), how many converged, the violations;
    IBVS from the default summary (a tuning changes only the MPC)."""
    lines = ["| cell | episodes | controller | MPC, the cell's weights | MPC, tuning `fast` | IBVS |", "| --- | --- | --- | --- | --- | --- |"]
    for cell, label, base, fast in rows:
        ctrl = base["controllers"]
        lines.append(f"| {cell} | {base['episodes']} (seed {base['seed']}) | {label} | {_convergence_cell(ctrl.get(label))} | "
                     f"{_convergence_cell(None if fast is None else fast['controllers'].get(label))} | {_convergence_cell(ctrl.get('ibvs'))} |")
    return "\n".join(lines)

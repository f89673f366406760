"""Short console forms of the fit's long messages.

The console gets one short line per event; the report (``summary.md``, ``result.json``) keeps
the full text.  A soil problem's message names the densities, the constants and the fix, a few
hundred characters: printed once per iteration it buries the progress and the result table.
"""

from __future__ import annotations

import os
import re

__all__ = ["short_reason", "brief", "refusal_line", "report_line", "trial_events",
           "event_lines", "plain_table"]

#: the longest reason printed on the console, characters
REASON_LIMIT = 60


def short_reason(text: str, limit: int = REASON_LIMIT) -> str:
    """The head of a problem message: the text before its first ``:``, ``;`` or `` (``,
    cut to ``limit`` characters (``"the loading curve is not monotone"``)."""
    head = re.split(r":|;| \(", str(text), maxsplit=1)[0].strip()
    return head if len(head) <= limit else head[:limit - 1].rstrip() + "…"


def brief(message: str) -> str:
    """A stop message with its parenthesised reason shortened by :func:`short_reason`:
    ``"..., on the edge of the usable soils (the loading curve is not monotone)"``."""
    head, sep, rest = str(message).partition(" (")
    return head + (f" ({short_reason(rest)})" if sep else "")


def refusal_line(count: int, reason: str) -> str:
    """The console line of one iteration's refused trial steps:
    ``"3 trial steps refused: the loading curve is not monotone; more damping"``."""
    steps = "step" if count == 1 else "steps"
    return f"{count} trial {steps} refused: {short_reason(reason)}; more damping"


def report_line(out: str, plots: bool = True) -> str:
    """The console's last line: where a fit's report is (``summary.md`` in ``out``)."""
    return (f"report: {os.path.join(out, 'summary.md')} (with result.json"
            + (" and the fit_*.png plots" if plots else "") + ")")


def trial_events(history) -> list[dict]:
    """The iterations of a fit's ``history`` whose trial steps were refused (not a usable
    soil) or rejected (unusable, or an unstable run), with the full reasons: what the report
    keeps of what the console shortened."""
    out = []
    for h in history or []:
        event = {}
        if h.get("refusals"):
            event.update(refused=int(h["refusals"]), reason=h.get("refused_because"))
        if h.get("unusable_soil"):
            event["unusable_soil"] = h["unusable_soil"]
        if h.get("unstable"):
            event["unstable"] = list(h["unstable"])
        if event:
            out.append({"iteration": h.get("iteration"), **event})
    return out


def event_lines(events, prefix: str = "") -> list[str]:
    """Plain-text lines (full reasons) of :func:`trial_events`, one per iteration."""
    lines = []
    for e in events:
        parts = []
        if e.get("refused"):
            parts.append(f"{e['refused']} trial step(s) refused, more damping each: "
                         f"{e.get('reason')}")
        if e.get("unusable_soil"):
            parts.append(f"trial step rejected, not a usable soil: {e['unusable_soil']}")
        if e.get("unstable"):
            parts.append("trial step rejected, unstable run of " + "; ".join(e["unstable"]))
        lines.append(f"{prefix}iteration {e.get('iteration')}: " + "; ".join(parts))
    return lines


def plain_table(head, rows) -> str:
    """A plain-text table: ``head`` and every row right-aligned in columns two spaces apart,
    a rule of dashes under the head (cells are printed with ``str``)."""
    widths = [max(len(str(r[i])) for r in [head] + list(rows)) for i in range(len(head))]

    def line(r):
        return "  ".join(str(c).rjust(w) for c, w in zip(r, widths))
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(r) for r in rows])

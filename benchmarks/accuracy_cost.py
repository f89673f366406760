"""Error against CPU-seconds: which option buys accuracy cheapest (not a test).

Reads the ``--json`` files of ``convergence.py`` runs (one per option, e.g. one per transfer,
each with its resolutions), takes the converged value of each series from one of them
(``--reference``: its Richardson values; default the first file), and plots each run's error
against its run CPU-seconds (the sum over the series' cases at one resolution) in one figure,
one panel per series.  Prints the same as a table.

    .venv/bin/python benchmarks/convergence.py --transfer apic --json apic.json
    .venv/bin/python benchmarks/convergence.py --transfer fmpm:16 --json fmpm16.json
    .venv/bin/python benchmarks/accuracy_cost.py fmpm16.json apic.json \\
        --out docs/figures/accuracy_per_cost.png
"""

from __future__ import annotations

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SERIES = [("flat_qs", "flat, quasi-steady"), ("flat_peak", "flat, peak"),
          ("hemi_qs", "hemisphere, quasi-steady"), ("cone_cx", "cone, quasi-steady Cx")]
CASE = {"flat_qs": "flat", "flat_peak": "flat", "hemi_qs": "hemi", "cone_cx": "cone"}


def load(path):
    with open(path) as fh:
        data = json.load(fh)
    label = data.get("label") or os.path.splitext(os.path.basename(path))[0]
    return label, data


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="convergence.py --json files")
    ap.add_argument("--reference", help="the file whose Richardson values are the converged "
                                        "values (default: the first run)")
    ap.add_argument("--out", default="accuracy_per_cost.png")
    ap.add_argument("--labels", help="the runs' names in the figure, separated by ';' "
                                     "(default: each file's own label)")
    args = ap.parse_args()
    runs = [load(p) for p in args.runs]
    if args.labels:
        names = args.labels.split(";")
        if len(names) != len(runs):
            ap.error(f"--labels names {len(names)} runs, but {len(runs)} files are given")
        runs = [(name, data) for name, (_, data) in zip(names, runs)]
    _, ref = load(args.reference) if args.reference else runs[0]
    fig, axes = plt.subplots(1, len(SERIES), figsize=(4 * len(SERIES), 3.6), sharey=True)
    print("| run | cells/R | run CPU s (4 cases) | " + " | ".join(l for _, l in SERIES) + " |")
    print("|---" * (3 + len(SERIES)) + "|")
    for label, data in runs:
        cells = sorted(data["rows"], key=int)
        cpu = [sum(v[2] for v in data["cost"][c].values()) for c in cells]
        for c, t in zip(cells, cpu):
            errs = [100 * (data["rows"][c][k] / ref[k]["richardson"] - 1) for k, _ in SERIES]
            print(f"| {label} | {c} | {t:.1f} | " + " | ".join(f"{e:+.1f}%" for e in errs) + " |")
        for ax, (key, title) in zip(axes, SERIES):
            err = [abs(data["rows"][c][key] / ref[key]["richardson"] - 1) * 100 for c in cells]
            # the CPU of the case that gives this series (the flat run gives two)
            case_cpu = [data["cost"][c][CASE[key]][2] for c in cells]
            ax.loglog(case_cpu, err, "o-", label=label)
            for c, x, y in zip(cells, case_cpu, err):
                ax.annotate(c, (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
            ax.set_title(title, fontsize=10)
            ax.set_xlabel("run CPU-seconds")
    for ax in axes:
        ax.axhline(10, color="0.7", lw=0.8, ls="--")
        ax.axhline(5, color="0.7", lw=0.8, ls=":")
        ax.grid(True, which="both", lw=0.3)
    axes[0].set_ylabel("|error| against the converged value, %")
    handles, names = axes[0].get_legend_handles_labels()
    rows = -(-len(names) // 4)  # the legend under the panels, four runs a row
    fig.legend(handles, names, loc="lower center", ncol=min(4, len(names)), fontsize=8)
    fig.suptitle("error against cost (labels: cells per radius)", fontsize=10)
    fig.tight_layout(rect=(0, 0.06 * rows + 0.02, 1, 1))
    fig.savefig(args.out, dpi=120)
    print(f"\nfigure: {args.out}")


if __name__ == "__main__":
    main()

"""float32 against float64 on the same four packings: the table of the study.

    python studies/dem_precision/compare.py

Reads ``runs/<precision>/<run>/result.json`` (the campaign's ensembles), writes ``compare.csv``
(one row per quantity and packing: float32, float64, their difference) and prints per quantity
the mean of the paired differences with its standard error (sd / sqrt(n)) beside the scatter over
packings (the sd of the float64 values), and two verdicts: whether the mean difference is within 2
standard errors of 0 (no bias detected), and whether it is below the packing scatter (the issue's
criterion). For u_top it also prints the relative differences pooled over both angles.
"""

import csv
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
QUANTITIES = (  # (run, result key, label)
    ("steady24", "u_top_m_s", "u_top(24 deg) [m/s]"),
    ("steady22", "u_top_m_s", "u_top(22 deg) [m/s]"),
    ("start10", "theta_start_deg", "theta_start(10 deg/s) [deg]"),
    ("stop10", "theta_stop_deg", "theta_stop(10 deg/s) [deg]"),
)


def values(precision: str, run: str, key: str):
    path = os.path.join(HERE, "runs", precision, run, "result.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return np.asarray(json.load(f)[key], float)


def main():
    rows, summary = [], []
    for run, key, label in QUANTITIES:
        a, b = values("float32", run, key), values("float64", run, key)
        if a is None or b is None:
            print(f"{run}: not run yet in {'float32' if a is None else 'float64'}")
            continue
        d = a - b
        n = d.size
        se = float(np.std(d, ddof=1) / np.sqrt(n))
        scatter = float(np.std(b, ddof=1))
        rows += [dict(quantity=run, packing=k, float32=a[k], float64=b[k], difference=d[k]) for k in range(n)]
        summary.append((run, label, float(a.mean()), float(b.mean()), float(d.mean()), se, scatter, n,
                        abs(float(d.mean())) <= 2 * se, abs(float(d.mean())) < scatter))
    with open(os.path.join(HERE, "compare.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["quantity", "packing", "float32", "float64", "difference"])
        w.writeheader()
        w.writerows(rows)
    for run, label, m32, m64, md, se, sc, n, in_se, in_scatter in summary:
        print(f"{run}: {label}: float32 {m32:.4g}, float64 {m64:.4g}, difference {md:+.3g} +- {se:.2g} "
              f"(n = {n}), packing sd {sc:.3g}: {'within' if in_se else 'beyond'} 2 SE, "
              f"{'below' if in_scatter else 'above'} the packing sd")
    rel = [values("float32", r, "u_top_m_s") / values("float64", r, "u_top_m_s") - 1 for r in ("steady24", "steady22")
           if values("float32", r, "u_top_m_s") is not None and values("float64", r, "u_top_m_s") is not None]
    if rel:
        rel = np.concatenate(rel)
        print(f"u_top, float32 / float64 - 1, pooled over the angles: {100 * rel.mean():+.2f} +- "
              f"{100 * rel.std(ddof=1) / np.sqrt(rel.size):.2f} % (n = {rel.size})")


if __name__ == "__main__":
    main()

"""The paper's laboratory protocol on the open chute (issue 31, item 4): the table of what the
Pouliquen-Forterre model says, from the two erosion.csv files that run.sh writes.

    python studies/open_chute_lab/lab_table.py      # writes lab_table.csv, prints key: value lines

One row per h_start and u_t, from the first run of each sequence (the filled layer): the onset
angle arctan mu_s(h) (the inertia-free start of this law), the inertia of each rate
(theta_threshold - onset, no reaction), the reaction time's tilt (theta_start - theta_threshold
with 0.25 s: rate x 0.25 s exactly), the rate effect on theta_start (1 deg/s minus 0.1 deg/s, with
the reaction time) split into inertia and reaction, the camera's velocity when the ramp stops (the
lab's measured u_t), h_stop and Delta h at both rates.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pandas as pd

HERE = os.path.dirname(os.path.abspath(__file__))
SLOW, FAST = 0.1, 1.0


def first_runs(reaction: str) -> pd.DataFrame:
    d = pd.read_csv(os.path.join(HERE, f"reaction_{reaction}", "erosion.csv"))
    return d[d["repeat"] == 0].set_index(["h_start_over_d", "u_t_m_s", "rate_deg_s"])


def table() -> pd.DataFrame:
    r0, r1 = first_runs("0"), first_runs("0.25")
    rows = []
    for h, ut in sorted({(h, u) for h, u, _ in r1.index}):
        a0, b0 = r0.loc[(h, ut, SLOW)], r0.loc[(h, ut, FAST)]
        a1, b1 = r1.loc[(h, ut, SLOW)], r1.loc[(h, ut, FAST)]
        onset = a1["theta_start_qs_deg"]
        inertia_slow, inertia_fast = a0["theta_start_deg"] - onset, b0["theta_start_deg"] - onset
        react_slow = a1["theta_start_deg"] - a1["theta_threshold_deg"]
        react_fast = b1["theta_start_deg"] - b1["theta_threshold_deg"]
        rows.append(dict(
            h_start_over_d=h, u_t_m_s=ut, theta_onset_deg=onset,
            inertia_slow_deg=inertia_slow, inertia_fast_deg=inertia_fast,
            reaction_slow_deg=react_slow, reaction_fast_deg=react_fast,
            theta_start_slow_deg=a1["theta_start_deg"], theta_start_fast_deg=b1["theta_start_deg"],
            rate_effect_deg=b1["theta_start_deg"] - a1["theta_start_deg"],
            rate_effect_inertia_deg=b1["theta_threshold_deg"] - a1["theta_threshold_deg"],
            rate_effect_reaction_deg=react_fast - react_slow,
            u_t_measured_slow_m_s=a1["u_t_measured_m_s"], u_t_measured_fast_m_s=b1["u_t_measured_m_s"],
            h_stop_slow_over_d=a1["h_stop_over_d"], h_stop_fast_over_d=b1["h_stop_over_d"],
            h_stop_fast_over_slow=b1["h_stop_over_d"] / a1["h_stop_over_d"],
            h_stop_inertia_free_over_d=a1["h_stop_qs_over_d"],
            delta_h_slow_over_d=a1["delta_h_over_d"], delta_h_fast_over_d=b1["delta_h_over_d"]))
    return pd.DataFrame(rows)


def main() -> int:
    t = table()
    out = os.path.join(HERE, "lab_table.csv")
    t.to_csv(out, index=False, float_format="%.4f")
    # the reaction-time split is exact: theta_threshold is the same with and without the reaction time
    r0, r1 = first_runs("0"), first_runs("0.25")
    same = np.nanmax(np.abs(r0["theta_threshold_deg"] - r1.loc[r0.index, "theta_threshold_deg"]))
    print(f"threshold_crossing_same_with_reaction_max_diff_deg: {same:.2e}")
    print(f"rate_effect_deg_range: {t.rate_effect_deg.min():.3f} {t.rate_effect_deg.max():.3f}")
    print(f"rate_effect_inertia_deg_range: {t.rate_effect_inertia_deg.min():.3f} {t.rate_effect_inertia_deg.max():.3f}")
    print(f"rate_effect_reaction_deg: {t.rate_effect_reaction_deg.mean():.4f}")
    print(f"h_stop_fast_over_slow_range: {t.h_stop_fast_over_slow.min():.3f} {t.h_stop_fast_over_slow.max():.3f}")
    for _rate, col in ((SLOW, "slow"), (FAST, "fast")):
        g = t.groupby("h_start_over_d")
        thr = g.apply(lambda x, c=col: x[f"theta_start_{c}_deg"].iloc[-1] - x[f"theta_start_{c}_deg"].iloc[0])
        print(f"threshold_effect_{col}_deg_u_t_0.02_to_0.1: " + " ".join(f"{v:.3f}" for v in thr.values))
        hs = g.apply(lambda x, c=col: x[f"h_stop_{c}_over_d"].iloc[-1] - x[f"h_stop_{c}_over_d"].iloc[0])
        print(f"h_stop_change_{col}_over_d_u_t_0.02_to_0.1: " + " ".join(f"{v:+.3f}" for v in hs.values))
        dh = g.apply(lambda x, c=col: x[f"delta_h_{c}_over_d"].iloc[-1] - x[f"delta_h_{c}_over_d"].iloc[0])
        print(f"delta_h_change_{col}_over_d_u_t_0.02_to_0.1: " + " ".join(f"{v:+.3f}" for v in dh.values))
    print(f"wrote: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

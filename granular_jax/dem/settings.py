"""Every default of the DEM in one place: :class:`Settings` (the ``granular-jax dem`` flags
read their defaults from its fields, and so do :func:`granular_jax.dem.prepare` and the
campaigns of :mod:`granular_jax.dem.flowcurve`), plus the default grids of the campaigns.

Stiffness: Table I divided by ``stiffness_scale`` (gamma by its square root), 100 by
default (float32 needs >= 100, see :mod:`granular_jax.dem.system`). From the table of
``studies/dem_stiffness`` (studies/dem_stiffness/dem_stiffness.py), against / 10: the angles, u_top(24 deg)
and the fitted (mu_s, beta) within 3 % or their errors; u_top(22 deg) 8.7 % high (2.5
standard errors of 2 packings), so / 100 is a cost compromise (/ 10: 3.5 x the CPU, float64);
the calibration of ``studies/dem_calibration`` runs at this default.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .._checks import check_nonnegative, check_positive, check_range
from ..params import Contact, Material
from ..protocol import DETECT_WINDOW_S
from .measure import MOMENTUM_TOL, PHI_MIN, STEADY_TOL, U_FLOW
from .system import FLOAT32_MIN_STIFFNESS, Law, check_dt_ratio

H_OVER_D = 20.0  # d: the thickness of one packing (dem prepare)
CAMPAIGN_H = "20,30"  # d: the thicknesses of a campaign (dem flow-curve, dem angles)
CAMPAIGN_ANGLES = "20:26:1"  # deg: the angle ladder of a flow curve
CAMPAIGN_RATES = "10,20"  # deg/s: the ramp rates of dem angles


@dataclasses.dataclass(frozen=True)
class Settings:
    """The numbers of a DEM packing, run and campaign besides its grid (SI / d units as named).

    Packings (:func:`granular_jax.dem.prepare.prepare`): pour (theta = 0, at most pour_s),
    flow at 24 deg until steady (at most flow_s), settle at 8 deg (at most settle_s).
    Steady before a ramp (the flow stage of a packing, the pre-flow of a stop ramp of
    ``dem run`` and of the campaigns): the steadiness test of steady runs (flowing, drift of
    u_top between the halves of the trailing ``steady_window_s`` < steady_tol, see
    :func:`granular_jax.dem.steady.flow_until_steady`), at least ``preflow_min_s``; past the
    limit (flow_s, preflow_s) the run fails with a message. ``steady_window_s = 0``: no
    test, the stage flows for exactly its limit (the old fixed durations). Steady runs: the last
    ``1 - transient_fraction`` of a run is its measurement window
    (:func:`granular_jax.dem.steady.steady_measure`). Campaigns: ``packings`` packings per
    thickness descend the angle ladder, ``duration_s`` per angle (``first_factor`` times
    that for the top angle, from rest), or with ``until_steady_s`` > 0 each angle until it
    is steady by the drift test and the momentum balance over the trailing
    ``steady_window_s`` (:func:`granular_jax.dem.steady.flow_until_balanced`), at most
    until_steady_s, then measured over duration_s; start ramps begin at rest at ``start_theta0_deg``,
    stop ramps from steady flow at ``theta_top_deg``. ``dem run``: at most ``run_s`` of
    simulated time; stop runs first flow at their start angle until steady (at most
    ``preflow_s``). runs.csv's ``steady_momentum``: steady, and the bulk
    |mu - tan theta| < ``momentum_tol`` (the momentum balance of a steady layer).
    """

    # a packing
    lx: float = 40.0  # period [d]
    seed: int = 0
    stiffness_scale: float = 100.0  # k_n, k_t divided by this (gamma by its sqrt)
    dt_over_tcol: float = 0.1  # time step [t_col]
    pour_s: float = 0.4
    flow_s: float = 10.0  # the flow stage at 24 deg runs until steady, at most this [s]
    settle_s: float = 1.0
    float32: bool = False
    # steady runs
    transient_fraction: float = 0.5
    steady_tol: float = STEADY_TOL
    momentum_tol: float = MOMENTUM_TOL  # steady_momentum: |bulk mu - tan theta| below this
    u_flow: float = U_FLOW  # m/s
    dz: float = 1.0  # profile bin [d]
    margin: float = 2.0  # d: bulk bins this far from base and surface
    phi_min: float = PHI_MIN
    # campaigns
    packings: int = 2
    duration_s: float = 1.0  # per ladder step [s]
    first_factor: float = 2.0  # the top angle runs first_factor x duration_s (from rest)
    until_steady_s: float = 0.0  # > 0: each ladder step flows until steady (drift, momentum), at most this [s]
    start_theta0_deg: float = 14.0  # start ramps of a campaign begin at rest here
    theta_top_deg: float = 26.0  # stop ramps of dem angles begin from steady flow here
    # ramps and dem run
    rate_deg_s: float = 1.0
    window_s: float = DETECT_WINDOW_S  # u_top averaging window of the detection [s]
    run_s: float = 5.0  # dem run: simulated time at most [s]
    preflow_s: float = 10.0  # stop ramps flow at their start angle until steady, at most this [s]
    steady_window_s: float = 1.0  # trailing window of the steadiness test before a ramp [s] (0: none)
    preflow_min_s: float = 0.0  # ... and flow at least this long [s]

    def validate(self) -> Settings:
        check_positive("lx", self.lx, "d")
        if int(self.packings) < 1:
            raise ValueError(f"packings must be >= 1, got {self.packings}")
        if int(self.seed) < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        check_positive("stiffness-scale", self.stiffness_scale)
        check_dt_ratio(self.dt_over_tcol)
        for k in ("duration_s", "first_factor", "u_flow", "dz", "pour_s", "flow_s", "settle_s", "steady_tol",
                  "window_s", "momentum_tol"):
            check_positive(k.replace("_", "-"), getattr(self, k))
        for k in ("preflow_s", "steady_window_s", "preflow_min_s", "until_steady_s"):
            check_nonnegative(k.replace("_", "-"), getattr(self, k))
        if self.until_steady_s > 0 and not self.steady_window_s > 0:
            raise ValueError("until-steady needs a steady window: steady-window must be > 0 s, got "
                             f"{self.steady_window_s}")
        if self.float32 and self.stiffness_scale < FLOAT32_MIN_STIFFNESS:
            raise ValueError(f"stiffness-scale: --float32 needs --stiffness-scale >= {FLOAT32_MIN_STIFFNESS:g} (the "
                             "overlaps are rounding noise in single precision below it), got "
                             f"{float(self.stiffness_scale):g}")
        if self.preflow_min_s > self.preflow_s:
            raise ValueError(f"preflow-min: {self.preflow_min_s:g} s is longer than the limit --preflow "
                             f"{self.preflow_s:g} s")
        if self.start_theta0_deg >= self.theta_top_deg:
            raise ValueError(f"theta0: start ramps begin at rest at {self.start_theta0_deg:g} deg, which must be "
                             f"below --theta-top {self.theta_top_deg:g} deg (where stop ramps flow)")
        check_range("transient-fraction", self.transient_fraction, 0.0, 1.0)
        check_range("phi-min", self.phi_min, 0.0, 1.0)
        return self

    def law(self, material: Material | None = None, contact: Contact | None = None) -> Law:
        """The contact law (Table I / stiffness_scale) with this time step, in internal units."""
        return Law.from_si(contact or Contact(), material or Material(), self.dt_over_tcol, self.stiffness_scale)

    @property
    def dtype(self):
        return jnp.float32 if self.float32 else jnp.float64

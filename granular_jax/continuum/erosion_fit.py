"""Lab runs in, material out: the open chute's friction law fitted to measured runs (issue 31, item 3).

Each measured run (a row of the lab ``runs.csv``, :data:`granular_jax.tables.LAB_RUNS`) is the
laboratory protocol of :func:`granular_jax.continuum.erosion.erosion_run` (fill h_start at theta0,
tilt at the rate, detect u_t at the camera, tilt on for the reaction time, hold, stop at u_stop):
the model gives theta_start(p) and h_stop(p) for the law's parameters p, and the fit minimises

    chi^2 = sum_i [(theta_i(p) - theta_i) / s_theta,i]^2 + [(h_i(p) - h_i) / s_h,i]^2

(s: the file's std columns, else :data:`THETA_STD_DEG` and :data:`H_STOP_STD_OVER_D`) by the
package's least-squares core (:func:`granular_jax.fitting.least_squares`: Levenberg-Marquardt on
log-parameters, the Jacobian row by row by reverse mode through both diffrax events of the run,
standard errors from the Gauss-Newton covariance; with std columns absolute, else scaled by
chi^2 / dof). Laws (:data:`LAWS`, pluggable: a :class:`Law` each):

- ``local``: mu(I), mu_s and beta;
- ``pouliquen``: Pouliquen-Forterre (:class:`granular_jax.rheology.PouliquenForterre`): zeta1, zeta2,
  zeta3, L, with beta fixed or fitted; fitted as zeta1, zeta3 - zeta1, zeta2 - zeta3 (all > 0: the
  law's order zeta1 <= zeta3 < zeta2 holds at every trial step), reported as the zetas with the
  covariance carried over.

Both laws are tested on runs made by the model itself (tests/test_erosion_fit.py). With
Pouliquen-Forterre, theta_start depends on zeta3 through the layer's onset, which the ramp's solve
starts at in closed form (``saint_venant.rest_onset_theta``), so reverse mode sees it.

The answer is the inertia-free pair of curves: theta_start(h) and h_stop(theta) (mu(I): eq 7 at
u_t and the kinematic-wave deposit at u_stop, both tending to arctan mu_s; Pouliquen-Forterre:
arctan mu_s(h) and L (tan z2 - tan theta) / (tan theta - tan z1)). A fit the law cannot make is
reported, not hidden: :attr:`ErosionFit.warnings` (chi^2 / dof with its p-value, a parameter at a
bound of its range, non-convergence, the fitting core's own warnings).

Gradient note (docs/erosion-fit.md): the derivative of an event time through diffrax's root find is
that of the step's dense output; with a linear one (a slope jumping at every step) d t_event / dp
is a saw-tooth of one step's period, and h at the event nearly cancels (dh/dt dt/dp against the
state's sensitivity), which made d h_stop 12 % off. The solver's dense output has a continuous
slope (``saint_venant.LocalQuadraticInterpolation``) and the fit steps at the CFL cap (diffrax
holds error-controlled steps fixed in reverse mode): 0.05 %.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import fitting
from ..params import RANGES, Material, Rheology
from ..protocol import Protocol
from ..rheology import PF_RANGES, PouliquenForterre, theta_start_qs
from .erosion import ChuteGeometry, ChuteOptions, erosion_run, h_stop_kinematic

THETA_STD_DEG = 0.2
"""Default precision of a measured theta_start [deg] where the file gives no std (the lab's
inclinometer and the ramp's step)."""
H_STOP_STD_OVER_D = 0.5
"""Default precision of a measured h_stop [d] where the file gives no std (half a grain)."""
P_VALUE_WARN = 1e-3
"""chi^2 of the fit more extreme than this (upper tail, dof = rows x 2 - parameters): a warning that
the law does not describe the runs."""
BOUND_MARGIN = 1e-3
"""A fitted parameter within this relative distance of a bound of its range is 'at the bound'."""

# columns of the data rows handed to the model (one row per run, SI)
_COLS = ("h_start_m", "rate_deg_s", "u_t_m_s", "u_stop_m_s", "reaction_s", "theta0_deg", "theta_start_deg",
         "h_stop_over_d", "theta_std_deg", "h_std_over_d")


@dataclasses.dataclass(frozen=True)
class Law:
    """A friction law the fit can name: ``fitted`` (the positive parameters LM works on),
    ``public`` (the reported names), ``make(p)`` the law from a dict of both fitted and fixed
    values (traced), ``to_public(values) -> dict`` and its Jacobian (for the covariance), the
    start values and the ranges of the public parameters (lo, hi)."""

    name: str
    fitted: tuple
    public: tuple
    make: Callable
    to_public: Callable
    start: dict
    ranges: dict


def _local(p):
    return Rheology(mu_s=p["mu_s"], beta=p["beta"])


def _pf(p):
    """The law of a (trial) point, its angles kept below 80 deg and L, beta inside their ranges
    (:data:`granular_jax.rheology.PF_RANGES`): the law checks them at run time, and a trial step of
    the fit beyond them must cost a larger loss, not stop the fit (the residuals are flat there)."""
    z1 = jnp.minimum(p["zeta1_deg"], 79.0)
    z3 = jnp.minimum(z1 + p["dzeta3_deg"], 79.5)
    z2 = jnp.minimum(z3 + p["dzeta2_deg"], 79.9)
    return PouliquenForterre(zeta1_deg=z1, zeta2_deg=z2, zeta3_deg=z3, beta=jnp.minimum(p["beta_pf"], 10.0),
                             L_m=jnp.minimum(p["L_m"], 1.0), gamma=p.get("gamma", 0.0), kappa=p.get("kappa", 1e-3))


def _pf_public(v):
    z1 = v["zeta1_deg"]
    z3 = z1 + v["dzeta3_deg"]
    out = dict(zeta1_deg=z1, zeta2_deg=z3 + v["dzeta2_deg"], zeta3_deg=z3, L_m=v["L_m"])
    if "beta_pf" in v:
        out["beta_pf"] = v["beta_pf"]
    return out


def law_spec(name: str, fit_beta: bool = False) -> Law:
    """The :class:`Law` of ``local`` or ``pouliquen`` (``fit_beta``: also fit Pouliquen-Forterre's beta)."""
    if name == "local":
        r = Rheology()
        return Law("local", ("mu_s", "beta"), ("mu_s", "beta"), _local, dict,
                   dict(mu_s=r.mu_s, beta=r.beta),
                   dict(mu_s=(0.0, RANGES["mu_s"][1]), beta=(RANGES["beta"][0], RANGES["beta"][1])))
    if name == "pouliquen":
        g = PouliquenForterre()
        fitted = ("zeta1_deg", "dzeta3_deg", "dzeta2_deg", "L_m") + (("beta_pf",) if fit_beta else ())
        public = ("zeta1_deg", "zeta2_deg", "zeta3_deg", "L_m") + (("beta_pf",) if fit_beta else ())
        ranges = {k: (PF_RANGES[k][0], PF_RANGES[k][1]) for k in ("zeta1_deg", "zeta2_deg", "zeta3_deg", "L_m")}
        ranges["beta_pf"] = (PF_RANGES["beta"][0], PF_RANGES["beta"][1])
        return Law("pouliquen", fitted, public, _pf, _pf_public,
                   dict(zeta1_deg=g.zeta1_deg, dzeta3_deg=g.zeta3_deg - g.zeta1_deg,
                        dzeta2_deg=g.zeta2_deg - g.zeta3_deg, L_m=g.L_m, beta_pf=g.beta), ranges)
    raise ValueError(f"friction must be one of {', '.join(LAWS)}, got {name!r}")


LAWS = ("local", "pouliquen")


def start_values(law: Law, given: dict) -> dict:
    """The fitted parameters' start values from public ones (``given``: any of law.public, and for
    Pouliquen-Forterre beta_pf); the law's defaults elsewhere. Checked: a one-line ValueError."""
    pub = dict(law.to_public(law.start))
    pub.update({k: float(v) for k, v in given.items() if v is not None})
    if law.name == "local":
        Rheology(mu_s=pub["mu_s"], beta=pub["beta"]).validate()
        return dict(mu_s=pub["mu_s"], beta=pub["beta"])
    beta = float(given.get("beta_pf") or law.start["beta_pf"])
    PouliquenForterre(zeta1_deg=pub["zeta1_deg"], zeta2_deg=pub["zeta2_deg"], zeta3_deg=pub["zeta3_deg"],
                      L_m=pub["L_m"], beta=beta).validate()
    if not pub["zeta3_deg"] > pub["zeta1_deg"]:
        raise ValueError(f"zeta3 must be > zeta1 to start a fit (the static branch above the dynamic one), got "
                         f"{pub['zeta3_deg']:g} <= {pub['zeta1_deg']:g} deg")
    x0 = dict(zeta1_deg=pub["zeta1_deg"], dzeta3_deg=pub["zeta3_deg"] - pub["zeta1_deg"],
              dzeta2_deg=pub["zeta2_deg"] - pub["zeta3_deg"], L_m=pub["L_m"], beta_pf=beta)
    return {k: x0[k] for k in law.fitted} | ({} if "beta_pf" in law.fitted else {"beta_pf": beta})


# ------------------------------------------------------------------------------------------- the model


@functools.lru_cache(maxsize=16)
def _residual_fn(law_name: str, geometry: ChuteGeometry, options: ChuteOptions, material_key: tuple):
    """fn(params, row) -> (2,) weighted residuals (theta_start, h_stop) of one run: one function
    object per (law, geometry, options, material), so the fitting core's jitted step compiles once
    for all fits with the same shapes."""
    material = Material(*material_key)
    make = law_spec(law_name).make

    def fn(params, row):
        r = dict(zip(_COLS, (row[i] for i in range(len(_COLS)))))
        theta, h = model_run(r, make(params), material, geometry, options)
        return jnp.stack([(theta - r["theta_start_deg"]) / r["theta_std_deg"],
                          (h - r["h_stop_over_d"]) / r["h_std_over_d"]])

    return fn


STEP_TOL = 1e3
"""rtol and atol of the fit's runs (:func:`fit_options`): the PID controller then never cuts a step
below the CFL cap, so the steps do not depend on the parameters."""


def fit_options(options: ChuteOptions) -> ChuteOptions:
    """``options`` with rtol = atol = :data:`STEP_TOL`: every step at the CFL cap (dt = cfl dx / s_max,
    the a-priori bound of :class:`ChuteOptions`), retried smaller only over the Courant limit.
    diffrax differentiates an adaptive solve with the step sizes held fixed (its PID controller
    stops their gradient), while finite differences see error-controlled steps move with the
    parameters: with rtol = 1e-3 that left d h_stop 3.5 % off even with a smooth dense output,
    0.05 % with these steps (docs/erosion-fit.md); the values move by 1e-5 relative (measured)."""
    return ChuteOptions(cfl=options.cfl, rtol=STEP_TOL, atol=STEP_TOL, max_steps=options.max_steps,
                        t_hold_max_s=options.t_hold_max_s, theta_limit_deg=options.theta_limit_deg)


def model_run(r: dict, law, material: Material, geometry: ChuteGeometry, options: ChuteOptions):
    """(theta_start [deg], h_stop / d) of one run (``r``: h_start_m, rate_deg_s, u_t_m_s,
    u_stop_m_s, reaction_s, theta0_deg; scalars, may be traced) under ``law`` (NaN where the model
    does not detect or does not stop), on the steps of :func:`fit_options`."""
    p = Protocol.start(r["rate_deg_s"], r["u_t_m_s"], r["theta0_deg"], hold=True)
    res = erosion_run(r["h_start_m"], p, r["u_stop_m_s"], law, material, geometry, fit_options(options),
                      reaction_s=r["reaction_s"])
    return res.theta_start_deg, res.h_stop_over_d


@functools.partial(jax.jit, static_argnames=("law_name", "geometry", "options"))
def _model_batch(params, rows, material, law_name, geometry, options):
    make = law_spec(law_name).make

    def one(row):
        r = dict(zip(_COLS, (row[i] for i in range(len(_COLS)))))
        return model_run(r, make(params), material, geometry, options)

    return jax.vmap(one)(rows)


def model_runs(params: dict, rows: np.ndarray, law: Law, material: Material, geometry: ChuteGeometry,
               options: ChuteOptions):
    """The model's (theta_start [deg], h_stop / d) for data rows (:func:`data_rows`), vmapped
    (one compile per law, grid and number of rows); ``params``: fitted and fixed values."""
    p = {k: jnp.asarray(v, dtype=float) for k, v in params.items()}
    th, h = _model_batch(p, jnp.asarray(rows), material, law.name, geometry, options)
    return np.asarray(th), np.asarray(h)


def data_rows(runs: dict, theta_std_deg: float = THETA_STD_DEG, h_std_over_d: float = H_STOP_STD_OVER_D):
    """The (n, 10) array of model inputs and weighted observations from :func:`tables.read_lab_runs`
    columns (one d for all rows: the material's; a ValueError otherwise), and that d [m]."""
    d = np.asarray(runs["d_m"], dtype=float)
    if np.ptp(d) > 1e-12 * d.max():
        i = int(np.flatnonzero(d != d[0])[0])
        raise ValueError(f"runs: row {i + 1}: d_m {d[i]:g} differs from row 1's {d[0]:g}: fit one material at a time")
    d0 = float(d[0])
    n = len(d)
    sd_t = np.asarray(runs.get("theta_start_std_deg", np.full(n, np.nan)), dtype=float)
    sd_h = np.asarray(runs.get("h_stop_std_m", np.full(n, np.nan)), dtype=float) / d0
    sd_t = np.where(np.isfinite(sd_t), sd_t, theta_std_deg)
    sd_h = np.where(np.isfinite(sd_h), sd_h, h_std_over_d)
    cols = dict(h_start_m=runs["h_start_m"], rate_deg_s=runs["rate_deg_s"], u_t_m_s=runs["u_t_m_s"],
                u_stop_m_s=runs["u_stop_m_s"], reaction_s=runs["reaction_s"], theta0_deg=runs["theta0_deg"],
                theta_start_deg=runs["theta_start_deg"], h_stop_over_d=np.asarray(runs["h_stop_m"]) / d0,
                theta_std_deg=sd_t, h_std_over_d=sd_h)
    return np.stack([np.asarray(cols[k], dtype=float) for k in _COLS], axis=1), d0


# ------------------------------------------------------------------------------------------- the fit


@dataclasses.dataclass
class ErosionFit:
    """Result of :func:`fit_runs`: the law's parameters (``values``, ``stderr``, public names; a
    Pouliquen-Forterre beta that was not fitted is in ``fixed``), chi2 and dof, ``absolute_sigma``
    (the file's std columns: chi2 tests the fit), the rows' model values and weighted residuals,
    ``warnings`` (lines), ``converged``, ``iterations``, the fitting core's :class:`FitResult`
    (``core``), and the law as an object (:meth:`law_object`)."""

    law: str
    values: dict
    stderr: dict
    cov: np.ndarray
    fixed: dict
    chi2: float
    dof: int
    p_value: float
    absolute_sigma: bool
    theta_model_deg: np.ndarray
    h_stop_model_over_d: np.ndarray
    residual_theta: np.ndarray
    residual_h: np.ndarray
    converged: bool
    iterations: int
    warnings: list
    core: fitting.FitResult
    d_m: float

    def law_object(self):
        """The fitted law: :class:`Rheology` or :class:`PouliquenForterre`."""
        v = {**self.fixed, **self.values}
        if self.law == "local":
            return Rheology(mu_s=v["mu_s"], beta=v["beta"])
        return PouliquenForterre(zeta1_deg=v["zeta1_deg"], zeta2_deg=v["zeta2_deg"], zeta3_deg=v["zeta3_deg"],
                                 L_m=v["L_m"], beta=v["beta_pf"])

    def summary(self) -> dict:
        out = dict(friction=self.law)
        for k in self.values:
            out[k] = self.values[k]
            out[f"{k}_stderr"] = self.stderr[k]
        out.update({k: v for k, v in self.fixed.items()})
        out.update(chi2=self.chi2, dof=self.dof, chi2_per_dof=self.chi2 / self.dof if self.dof else math.nan,
                   p_value=self.p_value, absolute_sigma=self.absolute_sigma, converged=self.converged,
                   iterations=self.iterations, warnings=list(self.warnings),
                   residual_theta_start=[float(x) for x in self.residual_theta],
                   residual_h_stop=[float(x) for x in self.residual_h])
        if self.law == "local":
            out["theta_repose_deg"] = math.degrees(math.atan(self.values["mu_s"]))
        return out


def _public_cov(law: Law, values: dict, cov: np.ndarray):
    """Covariance of the public parameters: J cov J^T with J = d public / d fitted (linear maps)."""
    names = law.fitted
    base = law.to_public(dict(values))
    jac = np.zeros((len(law.public), len(names)))
    for j, k in enumerate(names):
        bumped = dict(values)
        bumped[k] = values[k] + 1.0
        moved = law.to_public(bumped)
        for i, q in enumerate(law.public):
            jac[i, j] = moved[q] - base[q]  # exact: the maps are linear (sums) or the identity
    return base, jac @ cov @ jac.T


def fit_runs(runs: dict, friction: str = "local", *, material: Material = Material(),
             geometry: ChuteGeometry = ChuteGeometry(), options: ChuteOptions = ChuteOptions(),
             start: dict | None = None, fit_beta: bool = False, max_iter: int = 30) -> ErosionFit:
    """Fit the ``friction`` law (:data:`LAWS`) to lab runs (:func:`granular_jax.tables.read_lab_runs`
    columns) on the chute ``geometry`` (module docstring). ``material``: phi and rho (d comes from
    the runs); ``start``: start values by public name (mu_s, beta; zeta1_deg, zeta2_deg, zeta3_deg,
    L_m, beta_pf); ``fit_beta``: fit Pouliquen-Forterre's beta too (else it stays at start's beta_pf
    or the default 0.136). Needs float64. Raises ValueError (one line) on bad input, on fewer
    residuals than parameters, or where the model is not finite at the start values (naming rows)."""
    if friction not in LAWS:
        raise ValueError(f"friction must be one of {', '.join(LAWS)}, got {friction!r}")
    law = law_spec(friction, fit_beta)
    rows, d = data_rows(runs)
    material = Material(rho=material.rho, d=d, phi=material.phi, g=material.g).validate()
    if friction == "local" and np.any(rows[:, 3] <= 0):
        i = int(np.flatnonzero(rows[:, 3] <= 0)[0])
        raise ValueError(f"runs: row {i + 1}: u_stop_m_s must be > 0 with friction local (mu(I) never comes to rest)")
    x0 = start_values(law, start or {})
    fixed = {k: v for k, v in x0.items() if k not in law.fitted}
    absolute = bool(runs.get("weighted", False))
    fn = _residual_fn(friction, geometry, options, _material_key(material))
    term = fitting.Term(fn, jnp.asarray(rows), rows=True, name="runs")
    try:
        res = fitting.least_squares([term], x0, fit=law.fitted, fixed=fixed, max_iter=max_iter,
                                    absolute_sigma=absolute)
    except fitting.StartValueError as e:
        bad = e.rows.get("runs", [])
        rows_txt = ", ".join(str(i + 1) for i in bad[:8]) + (f" and {len(bad) - 8} more" if len(bad) > 8 else "")
        raise ValueError(f"the model does not detect or does not stop run(s) {rows_txt} at the start values "
                         f"({', '.join(f'{k} = {v:.4g}' for k, v in law.to_public(x0).items() if k in law.public)})"
                         ": give other start values, a longer hold or leave those runs out") from None
    r = np.asarray(res.residuals).reshape(-1, 2)
    m, n = r.size, len(law.fitted)
    chi2 = float(np.sum(r**2))
    dof = m - n
    from scipy import stats  # noqa: PLC0415 (the tail probability only)

    p_value = float(stats.chi2.sf(chi2, dof)) if dof > 0 else math.nan
    values, cov = _public_cov(law, res.values, np.asarray(res.cov))
    values = {k: float(values[k]) for k in law.public}
    se = np.sqrt(np.abs(np.diag(cov)))
    stderr = {k: float(se[i]) for i, k in enumerate(law.public)}
    th_m = rows[:, 6] + r[:, 0] * rows[:, 8]
    h_m = rows[:, 7] + r[:, 1] * rows[:, 9]
    # the fitting core names the fitted differences; a user reads the law's own angles
    warn = [w.replace("dzeta3_deg", "zeta3_deg - zeta1_deg").replace("dzeta2_deg", "zeta2_deg - zeta3_deg")
            for w in res.warnings]
    if dof > 0 and p_value < P_VALUE_WARN:
        how = "the files' std columns" if absolute else (f"the default precision {THETA_STD_DEG:g} deg and "
                                                          f"{H_STOP_STD_OVER_D:g} d (no std columns)")
        worst = int(np.argmax(np.max(np.abs(r), axis=1)))
        warn.append(f"the {friction} law does not fit these runs: chi2/dof = {chi2 / dof:.3g} (p = {p_value:.2g}) "
                    f"with {how}; the worst run is row {worst + 1} (residuals {r[worst, 0]:+.3g}, "
                    f"{r[worst, 1]:+.3g} sigma)")
    for k in law.public:
        lo, hi = law.ranges[k]
        v = values[k]
        if (lo is not None and lo > 0 and v <= lo * (1 + BOUND_MARGIN)) or v >= hi * (1 - BOUND_MARGIN):
            warn.append(f"{k} = {v:.4g} is at a bound of its range [{lo:g}, {hi:g}]: the data push the law out of "
                        "its physical range")
    if friction == "pouliquen":
        for k, what in (("dzeta3_deg", "zeta3 = zeta1"), ("dzeta2_deg", "zeta2 = zeta3")):
            if k in res.values and res.values[k] < 1e-3:
                warn.append(f"the fit runs to {what} (a bound of the law's order zeta1 <= zeta3 < zeta2)")
    return ErosionFit(friction, values, stderr, cov, {k: float(v) for k, v in fixed.items()}, chi2, dof, p_value,
                      absolute, th_m, h_m, r[:, 0], r[:, 1], bool(res.converged), int(res.iterations), warn, res, d)


def _material_key(material: Material) -> tuple:
    return tuple(float(getattr(material, f.name)) for f in dataclasses.fields(material))


# ------------------------------------------------------------------------------------------- the answer


def inertia_free_curves(fit: ErosionFit, h_over_d, theta_deg, u_t_m_s: float, u_stop_m_s: float,
                        material: Material = Material()) -> dict:
    """The fitted law without inertia, far from the chute's ends: theta_start(h) [deg] on the
    thicknesses h_over_d and h_stop(theta) / d on the angles theta_deg (mu(I): eq 7 at u_t_m_s and
    the kinematic-wave deposit at u_stop_m_s; Pouliquen-Forterre: arctan mu_s(h) and its h_stop(theta),
    any threshold). NaN where the law gives none (mu(I) below arctan mu_s)."""
    mat = Material(rho=material.rho, d=fit.d_m, phi=material.phi, g=material.g)
    law = fit.law_object()
    h = jnp.asarray(h_over_d, dtype=float) * fit.d_m
    th = jnp.deg2rad(jnp.asarray(theta_deg, dtype=float))
    if fit.law == "local":
        t_start = theta_start_qs(h, u_t_m_s, law, mat)
        above = jnp.tan(th) > law.mu_s
        h_stop = jnp.where(above, h_stop_kinematic(jnp.where(above, th, 1.0), u_stop_m_s, law, mat), jnp.nan)
    else:
        t_start = law.theta_start(h)
        h_stop = law.h_stop(th)
        h_stop = jnp.where(jnp.isfinite(h_stop), h_stop, jnp.nan)
    return dict(h_over_d=np.asarray(h_over_d, dtype=float), theta_start_deg=np.rad2deg(np.asarray(t_start)),
                theta_deg=np.asarray(theta_deg, dtype=float), h_stop_over_d=np.asarray(h_stop) / fit.d_m)


def synthetic_runs(law, h_start_over_d, rate_deg_s, u_t_m_s, u_stop_m_s, *, d_m: float = 7.5e-4,
                   material: Material = Material(), geometry: ChuteGeometry = ChuteGeometry(),
                   options: ChuteOptions = ChuteOptions(), reaction_s=0.0, theta0_deg=14.3,
                   theta_noise_deg: float = 0.0, h_noise_over_d: float = 0.0, seed: int = 0) -> dict:
    """Runs made by the model itself (one per element of the broadcast inputs), with Gaussian noise
    of the given standard deviations: columns as :func:`granular_jax.tables.read_lab_runs` returns
    (the std columns set to the noise where it is > 0). For tests and studies."""
    h, rate, ut, us, rs, t0 = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, dtype=float)) for a in
                                                    (h_start_over_d, rate_deg_s, u_t_m_s, u_stop_m_s, reaction_s,
                                                     theta0_deg)))
    n = h.size
    mat = Material(rho=material.rho, d=d_m, phi=material.phi, g=material.g)
    rows = np.stack([h * d_m, rate, ut, us, rs, t0, np.zeros(n), np.zeros(n), np.ones(n), np.ones(n)], axis=1)
    name = "local" if isinstance(law, Rheology) else "pouliquen"
    if name == "local":
        params = dict(mu_s=law.mu_s, beta=law.beta)
    else:
        params = dict(zeta1_deg=law.zeta1_deg, dzeta3_deg=law.zeta3_deg - law.zeta1_deg,
                      dzeta2_deg=law.zeta2_deg - law.zeta3_deg, L_m=law.L_m, beta_pf=law.beta)
    th, hs = model_runs(params, rows, law_spec(name), mat, geometry, options)
    rng = np.random.default_rng(seed)
    th = th + theta_noise_deg * rng.standard_normal(n)
    hs = hs + h_noise_over_d * rng.standard_normal(n)
    std = theta_noise_deg > 0 and h_noise_over_d > 0
    return dict(h_start_m=h * d_m, h_stop_m=hs * d_m, d_m=np.full(n, d_m), rate_deg_s=rate, u_t_m_s=ut,
                theta_start_deg=th, theta0_deg=t0, reaction_s=rs, u_stop_m_s=us,
                theta_start_std_deg=np.full(n, theta_noise_deg if std else np.nan),
                h_stop_std_m=np.full(n, h_noise_over_d * d_m if std else np.nan), weighted=std)


def fit_figure(fit: ErosionFit, rows: dict, curves: dict, path: str | None = None):
    """The fit as the paper's Fig. 6 shows runs: a) theta_start against h_start, b) h_stop against
    h_start, c) h_stop against theta_start (the deposit curve); measured runs as markers (with
    their std as bars where the file gave them), the fitted model's runs as lines (one per rate,
    u_t, reaction time and u_stop, through the runs' h_start), the inertia-free curves grey.
    ``rows``: fit.csv's columns; ``curves``: :func:`inertia_free_curves`. Returns the
    ``matplotlib.figure.Figure`` (saved to ``path`` when given)."""
    from matplotlib.figure import Figure  # noqa: PLC0415 (plotting only)

    r = {k: np.asarray(v) for k, v in rows.items()}
    h, th, hs = r["h_start_over_d"], r["theta_start_deg"], r["h_stop_over_d"]
    thm, hsm = r["theta_start_model_deg"], r["h_stop_model_over_d"]
    key = np.stack([r["rate_deg_s"], r["u_t_m_s"], r["reaction_s"], r["u_stop_m_s"]], axis=1)
    groups = np.unique(key, axis=0)
    fig = Figure(figsize=(14, 4.3))
    a, b, c = fig.subplots(1, 3)
    with_sd = fit.absolute_sigma and "theta_std_deg" in rows and "h_stop_std_over_d" in rows
    sd_t = np.asarray(rows["theta_std_deg"]) if with_sd else None
    sd_h = np.asarray(rows["h_stop_std_over_d"]) if with_sd else None
    for i, g in enumerate(groups):
        s = np.all(key == g, axis=1)
        o = np.argsort(h[s])
        col = f"C{i}"
        lab = f"{g[0]:g} deg/s, $u_t$ = {g[1]:g} m/s" + (f", {g[2]:g} s" if g[2] > 0 else "")
        a.errorbar(h[s][o], th[s][o], yerr=None if sd_t is None else sd_t[s][o], fmt="o", color=col, label=lab)
        a.plot(h[s][o], thm[s][o], "-", color=col)
        b.errorbar(h[s][o], hs[s][o], yerr=None if sd_h is None else sd_h[s][o], fmt="s", color=col, mfc="white",
                   label=lab)
        b.plot(h[s][o], hsm[s][o], "-", color=col)
        c.plot(th[s], hs[s], "o", color=col, label=lab)
        c.plot(thm[s][o], hsm[s][o], "-", color=col)
    a.plot(curves["h_over_d"], curves["theta_start_deg"], "--", color="0.45", lw=1.2,
           label="no inertia: " + ("eq 7" if fit.law == "local" else r"arctan $\mu_s(h)$"))
    if fit.law == "local":
        a.axhline(np.rad2deg(np.arctan(fit.values["mu_s"])), color="0.6", ls=":", lw=1, label=r"arctan $\mu_s$")
    c.plot(curves["theta_deg"], curves["h_stop_over_d"], "--", color="0.45", lw=1.2,
           label=r"no inertia: $h_{stop}(\theta)$" + (" (kinematic wave)" if fit.law == "local" else ""))
    lo, hi = np.nanmin(np.concatenate([hs, hsm])), np.nanmax(np.concatenate([hs, hsm]))
    c.set_ylim(0.0, 1.3 * hi if np.isfinite(hi) else None)
    c.set_xlim(np.nanmin(np.concatenate([th, thm])) - 0.5, np.nanmax(np.concatenate([th, thm])) + 1.0)
    del lo
    a.set_xlabel(r"$h_{start}$ / d")
    a.set_ylabel(r"$\theta_{start}$ [deg]")
    b.set_xlabel(r"$h_{start}$ / d")
    b.set_ylabel(r"$h_{stop}$ / d")
    c.set_xlabel(r"$\theta$ [deg] (the held angle)")
    c.set_ylabel(r"$h_{stop}$ / d")
    vals = ", ".join(f"{k} = {fit.values[k]:.4g} $\\pm$ {fit.stderr[k]:.2g}" for k in fit.values)
    fig.suptitle(f"{fit.law}: {vals}; $\\chi^2$/dof = {fit.chi2:.3g}/{fit.dof}"
                 + ("  (warnings: see fit.json)" if fit.warnings else ""), fontsize=10)
    a.set_title("a) markers: runs; lines: fitted model", fontsize=10)
    b.set_title(r"b) deposit $h_{stop}$", fontsize=10)
    c.set_title(r"c) $h_{stop}$ against the held angle", fontsize=10)
    for ax in (a, b, c):
        ax.legend(fontsize=7)
    if path is not None:
        from ..io import atomic_write  # noqa: PLC0415

        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, bbox_inches="tight", format="png"))
    return fig

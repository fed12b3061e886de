"""Inertia-corrected angles of repose: infer mu_s, beta from measured start/stop angles.

Each measurement i (an inclined chute ramped at |theta_dot_i| from theta0, thickness h_i,
start threshold u_t,i) is compared with the continuum model's threshold angle at the same
protocol (eqs 1-5, :func:`granular_jax.continuum.threshold_angle`):

    r_i = (theta_model(h_i, protocol_i; mu_s, beta) - theta_i) / sigma_i     [deg / deg]

and 0.5 sum r_i^2 is minimised by the least-squares core of :mod:`granular_jax.fitting`
(Levenberg-Marquardt steps through optax, the Jacobian by reverse-mode autodiff through
every transient solve and its event, the dataset solved as one batch). sigma_i is the
row's ``theta_std_deg`` (default 1 deg, i.e. unweighted). The inertia-free angle of repose
is arctan(mu_s) (eq 6 with u_t = 0); each row's quasi-static angle is eq 7,
u_6(h_i; theta) = u_t,i for start rows and arctan(mu_s) for stop rows (eq 6 with the stop
threshold, arctan(mu_s) when it is 0), and the protocol bias is measured minus quasi-static.

Python::

    from granular_jax.debias import debias
    from granular_jax.tables import read_angles
    res = debias(read_angles("angles.csv"))
    print(res.mu_s, res.mu_s_stderr, res.theta_repose_deg, res.theta_repose_stderr_deg)
    res.rows  # per measurement: theta_model_deg, theta_qs_deg, bias_deg, residual_deg

``model="nonlocal"`` fits the nonlocal granular fluidity rheology instead
(:class:`granular_jax.rheology.Nonlocal`: mu_s, beta and the nonlocal amplitude A; t0 and g_min
fixed), inertia included as always (it is physics, not a parameter); stop rows then need a stop
threshold u_t_m_s > 0. Each result carries chi^2 = sum r_i^2 and the information criteria
AIC = chi^2 + 2 k and BIC = chi^2 + k ln n (k fitted parameters, n measurements; Gaussian
errors of the given sigma_i, constants dropped, so only differences between models on the
same data mean anything): the model with the lower BIC is the one the data want.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_choice
from .continuum.ramps import SolverOptions, steady_start_angle, threshold_angle
from .fitting import FitResult, Term, check_start, least_squares
from .params import Material, Rheology
from .protocol import Protocol
from .rheology import Nonlocal, theta_start_qs
from .sweep import protocol_columns, solve_batch
from .tables import read_angles, validate_angles

class _AngleFn(eqx.Module):
    """Residual of one measurement: (theta_model - theta) / sigma, shape (1,)."""

    options: SolverOptions = eqx.field(static=True)
    ngf: Nonlocal | None = eqx.field(static=True, default=None)  # the NGF t0, g_min (A fitted), or local

    def __call__(self, params, row):
        mat = Material(rho=row["rho"], d=row["d"], phi=params.get("phi", row["phi"]), g=row["g"])
        if self.ngf is None:
            rheology = Rheology(mu_s=params["mu_s"], beta=params["beta"])
        else:
            rheology = Nonlocal(mu_s=params["mu_s"], beta=params["beta"], A=params.get("A", self.ngf.A),
                                t0=self.ngf.t0, g_min=self.ngf.g_min)
        res = threshold_angle(row["h"], Protocol.of(row), rheology, mat, self.options)
        theta = jnp.where(res.detected, res.theta_deg, row["limit"])  # finite, flat where never detected
        return ((theta - row["theta"]) / row["sigma"])[None]


def _rows(m: dict, material: Material, options: SolverOptions) -> dict:
    n = len(m["h_m"])
    prot = Protocol.from_columns(m["is_stop"], m["rate_deg_s"], m["u_t_m_s"], m["theta0_deg"])
    data = dict(h=m["h_m"], **protocol_columns(prot), d=m["d_m"], phi=m["phi"],
                rho=np.full(n, float(material.rho)), g=np.full(n, float(material.g)), theta=m["theta_deg"],
                sigma=m["theta_std_deg"], limit=np.where(m["is_stop"], -1.0, 1.0) * options.theta_limit_deg)
    return {k: jnp.asarray(np.asarray(v, dtype=float)) for k, v in data.items()}


def angle_term(measurements: dict, material: Material = Material(), options: SolverOptions = SolverOptions(),
               ngf: Nonlocal | None = None) -> Term:
    """The debias loss as a :class:`granular_jax.fitting.Term` (rows solved by ``lax.map``);
    ``ngf``: the NGF rheology whose t0 and g_min are kept (None: the local model)."""
    return Term(_AngleFn(options, ngf), _rows(measurements, material, options), True, "angles")


def initial_guess(m: dict) -> dict:
    """Start between the stop and start angles: arctan(mu_s) lies below every start angle
    and (for u_stop = 0) above every stop angle of a slow thin layer."""
    st, sp = m["theta_deg"][~m["is_stop"]], m["theta_deg"][m["is_stop"]]
    if len(st) and len(sp):
        t = 0.5 * (np.min(st) + np.max(sp))
    elif len(st):
        t = np.min(st) - 1.0
    else:
        t = np.max(sp)
    return dict(mu_s=float(np.clip(np.tan(np.deg2rad(t)), 0.05, 2.0)), beta=0.9)


@dataclasses.dataclass
class DebiasResult:
    """mu_s, beta (+ stderr), theta_repose_deg = arctan(mu_s) and its stderr, the fit, and
    ``rows``: the measurements with theta_model_deg, theta_qs_deg, bias_deg, residual_deg."""

    fit: FitResult
    rows: dict
    theta_repose_deg: float
    theta_repose_stderr_deg: float
    material: Material
    options: SolverOptions
    model: str = "local"

    @property
    def chi2(self) -> float:
        """sum r_i^2 of the weighted residuals at the optimum."""
        return float(np.sum(np.asarray(self.fit.residuals) ** 2))

    @property
    def aic(self) -> float:
        """AIC = chi^2 + 2 k (k fitted parameters)."""
        return self.chi2 + 2 * len(self.fit.names)

    @property
    def bic(self) -> float:
        """BIC = chi^2 + k ln n (n measurements)."""
        return self.chi2 + len(self.fit.names) * math.log(len(self.rows["theta_deg"]))

    @property
    def mu_s(self):
        return self.fit.mu_s

    @property
    def beta(self):
        return self.fit.beta

    @property
    def mu_s_stderr(self):
        return self.fit.stderr["mu_s"]

    @property
    def beta_stderr(self):
        return self.fit.stderr["beta"]

    @property
    def warnings(self):
        return self.fit.warnings

    def summary(self) -> dict:
        out = self.fit.summary()
        out.update(theta_repose_deg=self.theta_repose_deg, theta_repose_stderr_deg=self.theta_repose_stderr_deg,
                   residuals_deg=self.rows["residual_deg"], model=self.model, chi2=self.chi2, aic=self.aic,
                   bic=self.bic, information_criterion="chi2 + penalty (theta_std_deg as the errors)")
        return out


def quasi_static_angles(m: dict, rheology: Rheology, material: Material = Material()) -> np.ndarray:
    """Per row [deg]: eq 7 for start rows (u_6(h; theta) = u_t), arctan(mu_s) for stop rows
    with u_stop = 0 (eq 7 with u_stop otherwise)."""
    thr = np.where(m["u_t_m_s"] > 0, m["u_t_m_s"], 1.0)
    out = np.empty(len(thr))
    groups = {}
    for i, key in enumerate(zip(m["d_m"].tolist(), m["phi"].tolist())):
        groups.setdefault(key, []).append(i)
    for (d, phi), idx in groups.items():  # one vectorised eq 7 solve per (d, phi)
        mat = Material(rho=material.rho, d=d, phi=phi, g=material.g)
        idx = np.asarray(idx)
        out[idx] = np.asarray(theta_start_qs(m["h_m"][idx], thr[idx], rheology, mat))
    out = np.where(m["u_t_m_s"] > 0, out, float(np.arctan(rheology.mu_s)))
    return np.rad2deg(out)


def nonlocal_quasi_static_angles(m: dict, rheology: Nonlocal, material: Material = Material(),
                                 options: SolverOptions = SolverOptions()) -> np.ndarray:
    """Per row [deg], the NGF counterparts of :func:`quasi_static_angles`: start rows where the
    steady NGF flow's u_top = u_t (:func:`granular_jax.continuum.ramps.steady_start_angle`), stop
    rows where h = h_stop(theta) (tan theta = mu_s + (pi A d / 2 h)^2)."""
    ssa = jax.jit(steady_start_angle, static_argnames="options")
    out = np.empty(len(m["h_m"]))
    for i in range(len(out)):
        mat = Material(rho=material.rho, d=float(m["d_m"][i]), phi=float(m["phi"][i]), g=material.g)
        if m["is_stop"][i]:
            x = 0.5 * math.pi * float(rheology.A) * float(m["d_m"][i]) / float(m["h_m"][i])
            out[i] = math.degrees(math.atan(float(rheology.mu_s) + x * x))
        else:
            out[i] = float(ssa(float(m["h_m"][i]), float(m["u_t_m_s"][i]), rheology, mat, options=options))
    return out


def debias(
    measurements: dict,
    *,
    fit=("mu_s", "beta"),
    x0: dict | None = None,
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    model: str = "local",
    nonlocal_rheology: Nonlocal = Nonlocal(),
    **kwargs,
) -> DebiasResult:
    """Fit mu_s, beta (and phi if in ``fit``) to measured start/stop angles.

    measurements: the dict of :func:`read_angles` / :func:`validate_angles` (SI, degrees).
    ``model``: "local" (mu(I)) or "nonlocal" (NGF; ``fit`` then defaults to mu_s, beta, A, started
    from ``nonlocal_rheology``, whose t0 and g_min are kept). Returns a :class:`DebiasResult`
    (with chi2, aic, bic); ``result.warnings`` says when the data cannot constrain a parameter.
    kwargs go to :func:`granular_jax.fitting.least_squares`.
    """
    check_choice("model", model, ("local", "nonlocal"))
    x0 = check_start(x0)
    if isinstance(measurements, str):
        measurements = read_angles(measurements)
    elif "is_stop" not in measurements:
        measurements = validate_angles(measurements)
    ngf = None
    if model == "nonlocal":
        ngf = nonlocal_rheology.validate()
        if np.any(measurements["is_stop"] & ~(measurements["u_t_m_s"] > 0)):
            raise ValueError("u_t_m_s of stop rows must be > 0 m/s with the nonlocal model (NGF arrest is "
                             "asymptotic: give the stop threshold, e.g. 7e-4 m/s)")
        fit = ("mu_s", "beta", "A") if tuple(fit) == ("mu_s", "beta") else fit
    start = dict(initial_guess(measurements), phi=float(material.phi))
    if ngf is not None:
        start["A"] = float(ngf.A)
    start.update(x0 or {})
    term = angle_term(measurements, material, options, ngf)
    res = least_squares([term], start, fit, {}, **kwargs)
    r = np.asarray(res.residuals) * measurements["theta_std_deg"]
    model = measurements["theta_deg"] + r
    rheo = Rheology(mu_s=res.mu_s, beta=res.beta)
    mat = material if "phi" not in fit else Material(rho=material.rho, d=material.d, phi=res.phi, g=material.g)
    m_qs = dict(measurements, phi=np.full(len(r), res.phi)) if "phi" in fit else measurements
    if ngf is None:
        qs = quasi_static_angles(m_qs, rheo, mat)
    else:
        rheo = Nonlocal(mu_s=res.mu_s, beta=res.beta, A=res.values.get("A", ngf.A), t0=ngf.t0, g_min=ngf.g_min)
        qs = nonlocal_quasi_static_angles(m_qs, rheo, mat, options)
    rows = dict(measurements, theta_model_deg=model, theta_qs_deg=qs, bias_deg=measurements["theta_deg"] - qs,
                residual_deg=r)
    rep = math.degrees(math.atan(res.mu_s))
    rep_se = math.degrees(res.stderr["mu_s"] / (1 + res.mu_s**2))
    return DebiasResult(res, rows, rep, rep_se, mat, options, model)


def table(result: DebiasResult) -> list[dict]:
    """Rows of debias.csv: each measurement beside the model and quasi-static angles."""
    r = result.rows
    out = []
    for i in range(len(r["theta_deg"])):
        out.append(dict(protocol="stop" if r["is_stop"][i] else "start", h_m=r["h_m"][i],
                        h_over_d=r["h_m"][i] / r["d_m"][i], rate_deg_s=r["rate_deg_s"][i], u_t_m_s=r["u_t_m_s"][i],
                        theta_deg=r["theta_deg"][i], theta_std_deg=r["theta_std_deg"][i],
                        theta_model_deg=r["theta_model_deg"][i], residual_deg=r["residual_deg"][i],
                        theta_qs_deg=r["theta_qs_deg"][i], bias_deg=r["bias_deg"][i]))
    return out


def model_curves(result: DebiasResult, n_h: int = 12) -> dict:
    """Fitted transient and quasi-static angles against h for each (protocol, rate, u_t) of the
    data: {(protocol, rate, u_t): dict(h_over_d, theta_deg, theta_qs_deg)}."""
    r, mat = result.rows, result.material
    d = float(np.median(r["d_m"]))
    mat = Material(rho=mat.rho, d=d, phi=float(np.median(r["phi"])) if "phi" not in result.fit.names else mat.phi,
                   g=mat.g)
    hd = r["h_m"] / r["d_m"]
    hs = np.geomspace(max(2.0, 0.7 * hd.min()), 1.3 * hd.max(), n_h)
    keys = sorted({("stop" if s else "start", float(a), float(u), float(t0)) for s, a, u, t0 in
                   zip(r["is_stop"], r["rate_deg_s"], r["u_t_m_s"], r["theta0_deg"])})
    grid = [(k, h) for k in keys for h in hs]
    prot = Protocol.from_columns([k[0] for k, _ in grid], [k[1] for k, _ in grid], [k[2] for k, _ in grid],
                                 [k[3] for k, _ in grid])
    cols = dict(h=np.array([h * d for _, h in grid]), **protocol_columns(prot),
                mu_s=np.full(len(grid), result.mu_s), beta=np.full(len(grid), result.beta))
    out = solve_batch(cols, mat, result.options, progress=False)
    curves = {}
    rheo = Rheology(mu_s=result.mu_s, beta=result.beta)
    for j, (prot, rate, ut, _theta0) in enumerate(keys):
        th = out["theta_deg"][j * n_h:(j + 1) * n_h]
        if prot == "start":
            qs = np.rad2deg(np.asarray(theta_start_qs(hs * d, ut, rheo, mat)))
        elif ut > 0:
            qs = np.rad2deg(np.asarray(theta_start_qs(hs * d, ut, rheo, mat)))
        else:
            qs = np.full(n_h, math.degrees(math.atan(result.mu_s)))
        curves[(prot, rate, ut)] = dict(h_over_d=hs, theta_deg=th, theta_qs_deg=qs)
    return curves

"""Calibration of the mu(I) rheology (mu_s, beta, optionally phi) by least squares.

Three losses, each a vector of residuals r (the loss is 0.5 sum r^2), combinable:

1. local (:func:`local_term`): DEM depth bins, r_i = (mu_s + beta I_i - mu_i) / s_i (eq 4);
2. steady (:func:`steady_term`): steady runs, r_i = (u_6(theta_i, h_i) - u_top_i) / s_i, with
   u_6 the eq 6 surface velocity 2 (tan theta - mu_s) sqrt(phi g cos theta) h^{3/2} / (3 beta d)
   (phi and d per row from the table);
3. transient (:func:`transient_term`): u_top(t) recorded during a ramp against the diffrax
   solution of eqs 1-5 saved at the same times, differentiated through the solve with
   ``diffrax.RecursiveCheckpointAdjoint``.

``model="nonlocal"`` (:func:`calibrate`) fits the nonlocal granular fluidity rheology
(:class:`granular_jax.rheology.Nonlocal`: mu_s, beta and, unless fixed, the amplitude A; t0 and
g_min fixed) with the same losses: transient, the NGF (u, g) solve of the same ramp; steady, u_top
of the discrete steady NGF flow (:func:`granular_jax.continuum.model.nonlocal_steady_state`, on the
``options.n_cells`` grid: it departs from eq 6 near h_stop(theta) and is 0 below it); local, the
same mu_s + beta I (the homogeneous steady state of the fluidity equation: it does not involve A,
so A needs steady or transient data). Every fit carries chi^2 = sum r^2 and an information
criterion (:attr:`FitResult.aic`, :attr:`FitResult.bic`), so a local and a nonlocal fit of the
same data say whether A is needed (the lower one wins).

The fit itself is the least-squares core :func:`granular_jax.fitting.least_squares`
(Levenberg-Marquardt on log-parameters, Gauss-Newton standard errors, AIC / BIC).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_choice
from .continuum.model import NonlocalArgs, nonlocal_steady_state
from .continuum.ramps import SolverOptions, surface_velocity
from .fitting import PARAM_NAMES, FitResult, Term, check_start, least_squares
from .params import Material, Rheology
from .protocol import Protocol
from .rheology import Nonlocal, _steady_surface_velocity

LOSSES = ("local", "steady", "transient")
MODELS = ("local", "nonlocal")


# ----------------------------------------------------------------------------- local loss


def _local_fn(params, data):
    return (params["mu_s"] + params["beta"] * data["I"] - data["mu"]) / data["sigma"]


def local_term(I, mu, sigma=None) -> Term:
    """Local loss: r_i = (mu_s + beta I_i - mu_i) / sigma_i (eq 4); sigma default 1."""
    I, mu = jnp.asarray(I, dtype=float), jnp.asarray(mu, dtype=float)
    sigma = jnp.ones_like(mu) if sigma is None else jnp.broadcast_to(jnp.asarray(sigma, dtype=float), mu.shape)
    return Term(_local_fn, dict(I=I, mu=mu, sigma=sigma), False, "local")


def local_guess(I, mu) -> dict:
    """Linear least squares mu = mu_s + beta I (a starting point, clipped positive)."""
    a = np.stack([np.ones_like(np.asarray(I)), np.asarray(I)], 1)
    c = np.linalg.lstsq(a, np.asarray(mu), rcond=None)[0]
    return dict(mu_s=float(np.clip(c[0], 0.02, 3.0)), beta=float(np.clip(c[1], 0.02, 20.0)))


# ----------------------------------------------------------------------------- steady loss


def steady_model(params, theta, h, d, phi, g=9.81):
    """eq 6 surface velocity [m/s] for arrays theta [rad], h [m], d [m], phi (per row).

    Unchecked (the data were checked on reading): a trial step of the fit that leaves the
    domain (phi = exp(z) > 1, an overflow) is rejected on its loss instead of raising."""
    rheo = Rheology(mu_s=params["mu_s"], beta=params["beta"])
    mat = Material(d=d, phi=params.get("phi", phi), g=g)
    return _steady_surface_velocity(theta, h, rheo, mat)


def _steady_fn(params, data):
    u = steady_model(params, data["theta"], data["h"], data["d"], data["phi"], data["g"])
    return (u - data["u"]) / data["sigma"]


def steady_term(angle_deg, h_m, u_top_m_s, d_m, phi, sigma=None, g=9.81, ngf: Nonlocal | None = None,
                n_cells: int = 32) -> Term:
    """Steady loss: r_i = (u_6(theta_i, h_i; d_i, phi_i) - u_top_i) / sigma_i.

    sigma_i [m/s]: the given spread where finite and > 0, else |u_top_i| (relative residual).
    ngf: the NGF rheology (its t0, g_min; A where not fitted): u_6 is then the steady NGF u_top on
    ``n_cells`` cells (:func:`nonlocal_steady_model`); None: eq 6.
    """
    u = jnp.asarray(u_top_m_s, dtype=float)
    if sigma is None:
        sig = jnp.abs(u)
    else:
        s = jnp.asarray(sigma, dtype=float)
        sig = jnp.where(jnp.isfinite(s) & (s > 0), s, jnp.abs(u))
    shape = u.shape
    data = dict(theta=jnp.deg2rad(jnp.asarray(angle_deg, dtype=float)), h=jnp.asarray(h_m, dtype=float),
                d=jnp.broadcast_to(jnp.asarray(d_m, dtype=float), shape),
                phi=jnp.broadcast_to(jnp.asarray(phi, dtype=float), shape), u=u, sigma=sig,
                g=jnp.broadcast_to(jnp.asarray(g, dtype=float), shape))
    if ngf is not None:
        return Term(_SteadyNonlocalFn(int(n_cells), ngf), data, False, "steady")
    return Term(_steady_fn, data, False, "steady")


class _SteadyNonlocalFn(eqx.Module):
    """Steady loss of the NGF model: u_top of the discrete steady NGF flow at each row (vmapped)."""

    n_cells: int = eqx.field(static=True)
    ngf: Nonlocal = eqx.field(static=True)

    def __call__(self, params, data):
        u = nonlocal_steady_model(params, data["theta"], data["h"], data["d"], data["phi"], data["g"], self.ngf,
                                  self.n_cells)
        return (u - data["u"]) / data["sigma"]


def nonlocal_steady_model(params, theta, h, d, phi, g=9.81, ngf: Nonlocal = Nonlocal(), n_cells: int = 32):
    """u_top [m/s] of the steady NGF flow (:func:`~granular_jax.continuum.model.nonlocal_steady_state`)
    for arrays theta [rad], h [m], d [m], phi (per row); 0 where h <= h_stop(theta). params: mu_s,
    beta and optionally A, phi (else ``ngf.A`` and the rows' phi). Unchecked, as :func:`steady_model`."""

    def one(th, h_, d_, phi_, g_):
        ts = jnp.sqrt(d_ / g_)
        zero = jnp.zeros((), dtype=float)
        prot = Protocol(theta0=zero, theta_dot=zero, u_threshold=zero + jnp.inf, is_stop=zero, hold=zero)
        args = NonlocalArgs(H=h_ / d_, mu_s=params["mu_s"], beta=params["beta"], phi=params.get("phi", phi_),
                            protocol=prot, A=params.get("A", jnp.asarray(ngf.A, dtype=float)),
                            T0=jnp.asarray(ngf.t0, dtype=float) / ts, g_min=jnp.asarray(ngf.g_min, dtype=float) * ts)
        u, _, _ = nonlocal_steady_state(th, args, n_cells)
        return u[-1] * jnp.sqrt(g_ * d_)

    cols = (jnp.asarray(v, dtype=float) for v in (theta, h, d, phi, g))  # numpy constants trip custom_root
    return jax.vmap(one)(*cols)


def steady_guess(angle_deg, h_m, u_top_m_s, d_m, phi, g=9.81) -> dict:
    """Linearised eq 6: u 3 d / (2 sqrt(phi g cos) h^{3/2}) = tan(theta)/beta - mu_s/beta."""
    th = np.deg2rad(np.asarray(angle_deg, float))
    scale = 2 * np.sqrt(np.asarray(phi) * g * np.cos(th)) * np.asarray(h_m) ** 1.5
    y = np.asarray(u_top_m_s) * 3 * np.asarray(d_m) / scale
    a = np.stack([np.ones_like(th), np.tan(th)], 1)
    if len(th) < 2 or np.ptp(th) == 0:
        return dict(mu_s=0.274, beta=0.93)
    c = np.linalg.lstsq(a, y, rcond=None)[0]
    beta = 1.0 / c[1] if c[1] > 0 else 0.93
    return dict(mu_s=float(np.clip(-c[0] * beta, 0.02, 3.0)), beta=float(np.clip(beta, 0.02, 20.0)))


# ----------------------------------------------------------------------------- transient loss


def model_rheology(params, ngf: Nonlocal | None = None) -> Rheology:
    """The rheology of a fit's parameters: :class:`Rheology` (ngf None) or :class:`Nonlocal` with
    ngf's t0, g_min and its A unless A is fitted."""
    if ngf is None:
        return Rheology(mu_s=params["mu_s"], beta=params["beta"])
    return Nonlocal(mu_s=params["mu_s"], beta=params["beta"], A=params.get("A", ngf.A), t0=ngf.t0, g_min=ngf.g_min)


def _transient_fn(params, row, options, ngf=None):
    prot = Protocol.of(row)  # no threshold: the whole u_top(t) is compared
    mat = Material(rho=row["rho"], d=row["d"], phi=params.get("phi", row["phi"]), g=row["g"])
    u = surface_velocity(row["t"], row["h"], prot, model_rheology(params, ngf), mat, options)
    return (u - row["u"]) / row["sigma"]


class _TransientFn(eqx.Module):
    options: SolverOptions = eqx.field(static=True)
    ngf: Nonlocal | None = eqx.field(static=True, default=None)

    def __call__(self, params, row):
        return _transient_fn(params, row, self.options, self.ngf)


def transient_term(series, material: Material = Material(), options: SolverOptions = SolverOptions(),
                   max_points: int = 64, ngf: Nonlocal | None = None) -> Term:
    """Transient loss over ramps: r = (u_PDE(t_k) - u_top(t_k)) / sigma (ngf: the NGF rheology's
    (u, g) solve, its t0 and g_min kept; None: mu(I)).

    series: list of dicts with ``t_s`` (K,) [s] since the ramp began, ``u_top_m_s`` (K,),
    ``h_m``, ``protocol`` ("start"/"stop"), ``rate_deg_s`` (> 0), optional ``theta0_deg``,
    ``d_m``, ``phi``, ``sigma_m_s`` (default: the series' RMS u_top, so each ramp weighs
    alike). Each series is resampled to ``max_points`` times (linear interpolation) so all
    rows share one shape.
    """
    rows = []
    for j, s in enumerate(series):
        t, u = np.asarray(s["t_s"], float), np.asarray(s["u_top_m_s"], float)
        if t.shape != u.shape or t.ndim != 1:
            raise ValueError(f"transient series {j}: t_s and u_top_m_s must be 1-D of one length, got shapes "
                             f"{t.shape} and {u.shape}")
        bad = np.flatnonzero(~(np.isfinite(t) & np.isfinite(u)))
        if bad.size:  # a damaged series is named, never thinned without a word
            raise ValueError(f"transient series {j}: point {int(bad[0])} is not finite (t_s {t[bad[0]]:g}, "
                             f"u_top_m_s {u[bad[0]]:g})")
        ok = t > 0  # t = 0 is the initial state the model starts from
        t, u = t[ok], u[ok]
        if len(t) < 2:
            raise ValueError("a transient series has fewer than 2 finite points")
        order = np.argsort(t)
        t, u = t[order], u[order]
        tk = np.linspace(t[0], t[-1], max_points)
        uk = np.interp(tk, t, u)
        prot = Protocol.make(s["protocol"], s["rate_deg_s"], None, s.get("theta0_deg"))
        sig = s.get("sigma_m_s")
        sig = float(np.sqrt(np.mean(uk**2))) if sig is None else float(sig)
        if not sig > 0:
            raise ValueError("a transient series has u_top identically zero: nothing to fit")
        rows.append(dict(t=tk, u=uk, h=float(s["h_m"]), theta0=float(prot.theta0), theta_dot=float(prot.theta_dot),
                         u_threshold=0.0, is_stop=float(prot.is_stop), d=float(s.get("d_m", material.d)),
                         phi=float(s.get("phi", material.phi)), rho=float(material.rho), g=float(material.g),
                         sigma=sig))
    data = {k: jnp.asarray(np.stack([r[k] for r in rows])) for k in rows[0]}
    return Term(_TransientFn(options, ngf), data, True, "transient")


# ----------------------------------------------------------------------------- one call


def _check_data(what: str, data: dict, rules: dict) -> None:
    """The columns of ``data`` (a steady or local dict) against ``rules`` (key -> (ok(v), text)),
    one line naming the key and the first bad index; columns of one length (scalars broadcast)."""
    if not isinstance(data, dict):
        raise ValueError(f"{what}: must be a dict of columns, got {type(data).__name__}")
    cols, n = {}, None
    for k, (ok, text) in rules.items():
        if k not in data:
            if text.endswith("(optional)"):
                continue
            raise ValueError(f"{what}: missing column {k!r}")
        try:
            v = np.asarray(data[k], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: column {k!r} must be numbers") from None
        if v.ndim > 1:
            raise ValueError(f"{what}: column {k!r} must be 1-D, got shape {v.shape}")
        if v.ndim == 1:
            if n is not None and v.size != n[1]:
                raise ValueError(f"{what}: column {k!r} has {v.size} values, column {n[0]!r} {n[1]}")
            n = n or (k, v.size)
        cols[k] = (v, ok, text)
    for k, (v, ok, text) in cols.items():
        bad = np.flatnonzero(~np.atleast_1d(ok(v)))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"{what}: {k}[{i}] {text.replace(' (optional)', '')}, got {np.atleast_1d(v)[i]:g}")


_FINITE = np.isfinite
STEADY_RULES = dict(
    angle_deg=(lambda v: _FINITE(v) & (np.abs(v) < 90), "must be in (-90, 90) deg"),
    h_m=(lambda v: _FINITE(v) & (v > 0), "must be finite and > 0 m"),
    u_top_m_s=(lambda v: _FINITE(v) & (v > 0), "must be finite and > 0 m/s (the flowing steady runs)"),
    d_m=(lambda v: _FINITE(v) & (v > 0), "must be finite and > 0 m"),
    phi=(lambda v: _FINITE(v) & (v > 0) & (v < 1), "must be in (0, 1)"),
    sigma=(lambda v: ~_FINITE(v) | (v >= 0), "must be >= 0 or NaN (the relative error) (optional)"),
)
LOCAL_RULES = dict(
    I=(lambda v: _FINITE(v) & (v >= 0), "must be finite and >= 0"),
    mu=(lambda v: _FINITE(v), "must be finite"),
    sigma=(lambda v: _FINITE(v) & (v > 0), "must be finite and > 0 (optional)"),
)


def calibrate(
    *,
    local: dict | None = None,
    steady: dict | None = None,
    transient: list | None = None,
    fit=None,
    x0: dict | None = None,
    material: Material = Material(),
    options: SolverOptions = SolverOptions(),
    model: str = "local",
    nonlocal_rheology: Nonlocal = Nonlocal(),
    **kwargs,
) -> FitResult:
    """Fit mu_s, beta (and phi, A if in ``fit``) to any combination of the three losses.

    local: dict(I=, mu=[, sigma=]); steady: dict(angle_deg=, h_m=, u_top_m_s=, d_m=, phi=
    [, sigma=]); transient: list of series for :func:`transient_term`. x0 default: linear
    least squares on the local points, else on the steady points, else the paper's values.

    model: "local" (mu(I); fit default mu_s, beta) or "nonlocal" (NGF, :class:`Nonlocal`; fit
    default mu_s, beta, A, A started from ``nonlocal_rheology.A``; ``fit=("mu_s", "beta")`` keeps
    A fixed there; t0 and g_min are always kept). The steady NGF loss is solved on
    ``options.n_cells`` cells. The result's ``aic`` / ``bic`` compare models on the same data.
    kwargs go to :func:`least_squares` (``absolute_sigma=True`` when the sigmas are true errors).
    """
    check_choice("model", model, MODELS)
    x0 = check_start(x0)
    if steady is not None:
        _check_data("steady", steady, STEADY_RULES)
    if local is not None:
        _check_data("local", local, LOCAL_RULES)
    ngf = nonlocal_rheology.validate() if model == "nonlocal" else None
    if fit is None:
        fit = ("mu_s", "beta", "A") if ngf is not None else ("mu_s", "beta")
    fit = tuple(fit)
    if ngf is not None and "A" not in fit and x0 and "A" in x0:  # A fixed at the given value
        ngf = dataclasses.replace(ngf, A=float(x0["A"])).validate()
    terms, guess = [], None
    for k in fit:
        if k not in PARAM_NAMES:
            raise ValueError(f"fit: unknown parameter {k!r} (one of {', '.join(PARAM_NAMES)})")
    if "A" in fit and ngf is None:
        raise ValueError("fit: A (the nonlocal amplitude) needs model='nonlocal'")
    if "A" in fit and steady is None and not transient:
        raise ValueError("fit: A is not constrained by the local loss (mu_s + beta I does not involve it): "
                         "add steady or transient data, or fix A (fit=('mu_s', 'beta'))")
    if local is not None:
        terms.append(local_term(local["I"], local["mu"], local.get("sigma")))
        guess = local_guess(local["I"], local["mu"])
    if steady is not None:
        terms.append(steady_term(steady["angle_deg"], steady["h_m"], steady["u_top_m_s"], steady["d_m"],
                                 steady["phi"], steady.get("sigma"), float(material.g), ngf, options.n_cells))
        if guess is None:
            guess = steady_guess(steady["angle_deg"], steady["h_m"], steady["u_top_m_s"], steady["d_m"],
                                 steady["phi"], float(material.g))
    if transient:
        terms.append(transient_term(transient, material, options, ngf=ngf))
    if not terms:
        raise ValueError("no loss: give local, steady and/or transient data")
    start = dict(mu_s=0.274, beta=0.93, phi=float(material.phi))
    if ngf is not None:
        start["A"] = float(ngf.A)
    start.update(guess or {})
    start.update(x0 or {})
    fixed = dict(phi=float(material.phi)) if "phi" in fit else {}
    res = least_squares(terms, start, fit, fixed, **kwargs)
    if ngf is not None:
        res.model = "nonlocal"
        res.nonlocal_rheology = ngf
    return res

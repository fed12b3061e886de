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

The fitting core (:func:`least_squares`) works on log-parameters z = log p (so p > 0), takes
one jitted step per iteration (residuals and Jacobian by autodiff, direction, optax update),
and reports standard errors from the Gauss-Newton covariance at the optimum,
cov(p) = s^2 (J^T J)^{-1}, J = dr/dp, s^2 = 2 loss / (m - n) (the residual variance).
The default direction is Levenberg-Marquardt, delta = (J^T J + lam diag J^T J)^{-1} J^T r,
applied through an optax chain (each log-step clipped to [-1, 1] + sgd(1)), so a fit takes a handful of
evaluations; ``optimizer=optax.adam(...)`` gives plain gradient descent on J^T r instead.
The same core fits the start/stop angles of :mod:`granular_jax.debias`.

Information criteria (Gaussian residuals, constants common to every model on the same data
dropped, so only differences mean anything): with ``absolute_sigma`` (the sigma_i are the true
errors) AIC = chi^2 + 2 k, BIC = chi^2 + k ln m; otherwise (the default: the sigma_i are weights
and the error scale is estimated from the residuals, as the standard errors are)
AIC = m ln(chi^2 / m) + 2 k, BIC = m ln(chi^2 / m) + k ln m (k fitted parameters, m residuals).

Forward mode (jacfwd, ``diffrax.ForwardMode``) was measured here: through
``threshold_angle`` it gave d theta_start / d mu_s of 60-80 deg for h = 80-120 d where central
finite differences and reverse mode agree on 52.4, so solve-based terms use reverse mode, one
``value_and_grad`` (or ``jacrev``) per row under ``lax.map``: the full Jacobian at the cost of
one reverse pass over the batch.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .continuum.model import NonlocalArgs, nonlocal_steady_state
from .continuum.ramps import SolverOptions, surface_velocity
from .params import Material, Rheology
from .protocol import Protocol
from .rheology import Nonlocal, _steady_surface_velocity

PARAM_NAMES = ("mu_s", "beta", "phi", "A")
LOSSES = ("local", "steady", "transient")
MODELS = ("local", "nonlocal")


# ----------------------------------------------------------------------------- fitting core


class Term(NamedTuple):
    """One loss term: ``fn`` (static) and its ``data`` (a pytree of arrays).

    rows=False: ``fn(params, data) -> r`` (m,), Jacobian by jacfwd (closed forms).
    rows=True: data has a leading row axis, ``fn(params, row) -> r_row`` (k,), Jacobian row
    by row by reverse mode under ``lax.map`` (solve-based terms).
    """

    fn: Callable
    data: Any
    rows: bool = False
    name: str = ""


@dataclasses.dataclass
class FitResult:
    """Result of :func:`least_squares`.

    values, stderr: dict name -> float (SI / dimensionless); cov: (n, n) covariance of the
    fitted parameters; loss: 0.5 sum r^2 at the optimum; iterations: jitted steps taken;
    residuals: r (m,); jacobian: dr/dp (m, n); warnings: lines about poorly constrained
    parameters; history: loss per iteration.
    """

    names: tuple
    values: dict
    stderr: dict
    cov: np.ndarray
    loss: float
    iterations: int
    converged: bool
    residuals: np.ndarray
    jacobian: np.ndarray
    n_points: int
    warnings: list
    history: np.ndarray
    fixed: dict = dataclasses.field(default_factory=dict)
    absolute_sigma: bool = False
    model: str = "local"
    nonlocal_rheology: Nonlocal | None = None  # the NGF t0, g_min (and A where not fitted)

    def __getattr__(self, name):
        if name in PARAM_NAMES:
            d = self.__dict__
            if name in d.get("values", {}):
                return d["values"][name]
            if name in d.get("fixed", {}):
                return d["fixed"][name]
        if name.endswith("_stderr") and name[:-7] in self.__dict__.get("stderr", {}):
            return self.__dict__["stderr"][name[:-7]]
        raise AttributeError(name)

    @property
    def rheology(self) -> Rheology:
        """The fitted rheology: :class:`Rheology`, or :class:`Nonlocal` for ``model="nonlocal"``."""
        if self.model == "nonlocal":
            ngf = self.nonlocal_rheology or Nonlocal()
            A = self.values.get("A", self.fixed.get("A", float(ngf.A)))
            return Nonlocal(mu_s=self.mu_s, beta=self.beta, A=A, t0=ngf.t0, g_min=ngf.g_min)
        return Rheology(mu_s=self.mu_s, beta=self.beta)

    @property
    def chi2(self) -> float:
        """sum r_i^2 of the weighted residuals at the optimum (= 2 loss)."""
        return float(np.sum(np.asarray(self.residuals) ** 2))

    def _ic(self, penalty: float) -> float:
        m = int(self.n_points)
        if self.absolute_sigma:
            return self.chi2 + penalty
        return m * math.log(max(self.chi2, 1e-300) / m) + penalty

    @property
    def aic(self) -> float:
        """AIC: chi^2 + 2 k with ``absolute_sigma``, else m ln(chi^2 / m) + 2 k (module docstring)."""
        return self._ic(2.0 * len(self.names))

    @property
    def bic(self) -> float:
        """BIC: chi^2 + k ln m with ``absolute_sigma``, else m ln(chi^2 / m) + k ln m."""
        return self._ic(len(self.names) * math.log(self.n_points))

    def summary(self) -> dict:
        out = {}
        for k in self.names:
            out[k] = self.values[k]
            out[f"{k}_stderr"] = self.stderr[k]
        out.update(loss=self.loss, iterations=self.iterations, converged=self.converged, n_points=self.n_points,
                   warnings=list(self.warnings), model=self.model, chi2=self.chi2, aic=self.aic, bic=self.bic,
                   information_criterion="chi2 + penalty (absolute sigma)" if self.absolute_sigma else
                   "m ln(chi2 / m) + penalty (error scale estimated)")
        if self.model == "nonlocal":
            r = self.rheology
            out.update(A=float(r.A), t0=float(r.t0), g_min=float(r.g_min), A_fitted="A" in self.names)
        return out


def _params(z, names, fixed):
    p = dict(fixed)
    for i, k in enumerate(names):
        p[k] = jnp.exp(z[i])
    return p


def _term_rj(term: Term, z, names, fixed):
    """Residuals (m,) and Jacobian dr/dz (m, n) of one term."""
    if not term.rows:
        f = lambda zz: term.fn(_params(zz, names, fixed), term.data)
        return f(z), jax.jacfwd(f)(z)

    def one(row):
        f = lambda zz: term.fn(_params(zz, names, fixed), row)
        jac, r = jax.jacrev(lambda zz: _twice(f(zz)), has_aux=True)(z)
        return r, jac

    r, jac = jax.lax.map(one, term.data)
    return r.reshape(-1), jac.reshape(-1, z.shape[0])


def _twice(v):
    return v, v


def _residuals_jacobian(terms, z, names, fixed):
    rs, js = zip(*(_term_rj(t, z, names, fixed) for t in terms))
    return jnp.concatenate(rs), jnp.concatenate(js)


class _State(NamedTuple):
    z: jax.Array  # accepted point
    r: jax.Array
    jac: jax.Array
    loss: jax.Array
    lam: jax.Array
    trial: jax.Array  # point evaluated at the next step
    opt_state: Any
    delta: jax.Array  # max |step| proposed from the accepted point


@eqx.filter_jit
def _make_step(state: _State, terms, names, fixed, optimizer, lm: bool):
    """One iteration: evaluate r, J at the trial point; LM accept/reject; propose the next."""
    r, jac = _residuals_jacobian(terms, state.trial, names, fixed)
    loss = 0.5 * jnp.sum(r**2)
    ok = jnp.isfinite(loss) & jnp.all(jnp.isfinite(jac))
    accept = ok & ((loss <= state.loss) | (not lm))
    sel = lambda a, b: jnp.where(accept, a, b)
    z, r_acc, j_acc, l_acc = sel(state.trial, state.z), sel(r, state.r), sel(jac, state.jac), sel(loss, state.loss)
    g = j_acc.T @ r_acc
    if lm:
        lam = jnp.where(accept, jnp.maximum(state.lam * 0.3, 1e-9), state.lam * 10.0)
        a = j_acc.T @ j_acc
        dmat = jnp.diag(jnp.diag(a)) + 1e-12 * jnp.trace(a) * jnp.eye(a.shape[0]) + 1e-300
        direction = jnp.linalg.solve(a + lam * dmat, g)
    else:
        lam = state.lam
        direction = g
    # optax's adam bias correction computes ``decay ** count`` (python float ** int32 step
    # count), which jax_numpy_dtype_promotion='strict' rejects: the mixing is optax's own.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = optimizer.update(direction, state.opt_state, z)
    trial = optax.apply_updates(z, updates)
    new = _State(z, r_acc, j_acc, l_acc, lam, trial, opt_state, jnp.max(jnp.abs(updates)))
    return new, loss, accept


_LM_OPTIMIZER = optax.chain(optax.clip(1.0), optax.sgd(1.0))


def least_squares(
    terms,
    x0: dict,
    fit=("mu_s", "beta"),
    fixed: dict | None = None,
    *,
    optimizer: optax.GradientTransformation | None = None,
    max_iter: int | None = None,
    xtol: float = 1e-7,
    ftol: float = 1e-12,
    rtol_loss: float = 1e-6,
    absolute_sigma: bool = False,
) -> FitResult:
    """Minimise 0.5 sum r^2 over the positive parameters ``fit`` (names in x0).

    terms: sequence of :class:`Term`; x0: starting values (> 0); fixed: other parameters
    passed to the terms unchanged. optimizer None: Levenberg-Marquardt through
    optax.chain(clip(1), sgd(1)) on z = log p (each log-parameter's step clipped to [-1, 1] on
    its own: a global-norm clip let a parameter running off to 0, such as A, shrink the others'
    steps until the loss stalled away from their optimum), stopped when the proposed
    log-step is below ``xtol``, the damping saturates, or the loss has improved by less
    than ``rtol_loss`` (relative) on two evaluations in a row; any other optax transformation
    gets the gradient J^T r and stops when the relative loss change is below ``ftol``.
    absolute_sigma: residuals are already in units of their true errors (no s^2 scaling).
    """
    terms = tuple(terms)
    names = tuple(fit)
    fixed = {k: jnp.asarray(v, dtype=float) for k, v in (fixed or {}).items() if k not in names}
    for k in names:
        v = float(x0[k])
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"initial {k} must be finite and > 0, got {v:g}")
    lm = optimizer is None
    opt = _LM_OPTIMIZER if lm else optimizer
    max_iter = max_iter or (60 if lm else 2000)
    z0 = jnp.log(jnp.asarray([float(x0[k]) for k in names]))
    m = sum(int(np.size(jax.eval_shape(lambda t=t: _term_rj(t, z0, names, fixed)[0]))) for t in terms)
    n = len(names)
    if m < n:
        raise ValueError(f"{m} data point(s), fewer than the {n} parameters to fit ({', '.join(names)})")
    inf = jnp.asarray(jnp.inf, dtype=z0.dtype)
    state = _State(z0, jnp.zeros(m, z0.dtype), jnp.zeros((m, n), z0.dtype), inf, jnp.asarray(1e-3, z0.dtype), z0,
                   opt.init(z0), inf)
    history, converged, it = [], False, 0
    prev, stalled = math.inf, 0
    for it in range(1, max_iter + 1):  # noqa: B007 (it is reported after the loop)
        state, loss, accept = _make_step(state, terms, names, fixed, opt, lm)
        loss, accept = float(loss), bool(accept)
        history.append(loss)
        if lm:
            best = float(state.loss)
            if not math.isfinite(best):
                raise ValueError("the model is not finite at the initial parameters; give another initial guess")
            # solve-based losses have a noise floor (adaptive steps): stop when the accepted
            # loss has not improved by a relative rtol_loss on two evaluations in a row. A rejected
            # trial counts only after such a stall (at the floor trials are rejected); elsewhere it
            # just raises the damping (it once ended a fit at its starting point: two rejections
            # right after the first evaluation).
            if accept:
                stalled = stalled + 1 if prev - best <= rtol_loss * best else 0
            else:
                stalled = stalled + 1 if stalled > 0 else 0
            prev = best
            if float(state.delta) < xtol or float(state.lam) > 1e10 or best == 0.0 or stalled >= 2:
                converged = True
                break
        else:
            if abs(prev - loss) <= ftol * max(abs(loss), 1e-300):
                converged = True
                break
            prev = loss
    if not lm:  # the last trial point is the current iterate: evaluate it once more
        state, _, _ = _make_step(state._replace(loss=inf), terms, names, fixed, opt, True)
    res = _finish(state, names, fixed, m, it, converged, np.asarray(history), absolute_sigma)
    res.absolute_sigma = bool(absolute_sigma)
    return res


def evaluate(terms, params: dict, fit=("mu_s", "beta")):
    """(loss, dloss/dp (n,), r (m,), dr/dp (m, n)) at ``params`` (a dict with the names in fit)
    by the same autodiff path the fit uses; loss = 0.5 sum r^2."""
    names = tuple(fit)
    fixed = {k: jnp.asarray(v, dtype=float) for k, v in params.items() if k not in names}
    p = jnp.asarray([float(params[k]) for k in names])
    r, jz = _evaluate_jit(tuple(terms), jnp.log(p), names, fixed)
    jac = np.asarray(jz) / np.asarray(p)[None, :]
    r = np.asarray(r)
    return float(0.5 * np.sum(r**2)), jac.T @ r, r, jac


@eqx.filter_jit
def _evaluate_jit(terms, z, names, fixed):
    return _residuals_jacobian(terms, z, names, fixed)


def _finish(state, names, fixed, m, iterations, converged, history, absolute_sigma) -> FitResult:
    n = len(names)
    p = np.exp(np.asarray(state.z))
    r = np.asarray(state.r)
    jac = np.asarray(state.jac) / p[None, :]  # dr/dp = dr/dz / p
    loss = float(state.loss)
    warnings = []
    a = jac.T @ jac
    scale = np.sqrt(np.maximum(np.diag(a), 1e-300))
    a_n = a / np.outer(scale, scale)
    eig = np.linalg.eigvalsh(a_n)
    cond = eig[-1] / max(eig[0], 1e-300)
    if m > n:
        s2 = 1.0 if absolute_sigma else 2.0 * loss / (m - n)
    else:
        s2 = 1.0 if absolute_sigma else np.nan
        warnings.append(f"{m} data points for {n} parameters: no residual variance, standard errors are undefined")
    if cond > 1e12:
        cov = np.full((n, n), np.inf)
        warnings.append(f"the data cannot separate {', '.join(names)} (J^T J singular, condition {cond:.1e}): "
                        "standard errors are infinite; add thicknesses, rates or protocols")
    else:
        cov = s2 * np.linalg.inv(a_n) / np.outer(scale, scale)
    se = np.sqrt(np.abs(np.diag(cov)))
    values = {k: float(p[i]) for i, k in enumerate(names)}
    stderr = {k: float(se[i]) for i, k in enumerate(names)}
    if cond <= 1e12:
        for i, k in enumerate(names):
            if np.isfinite(se[i]) and se[i] > 0.25 * p[i]:
                warnings.append(f"{k} is poorly constrained by the data: {p[i]:.4g} +- {se[i]:.2g}")
        if n > 1 and np.all(np.isfinite(cov)):
            d = np.sqrt(np.diag(cov))
            corr = cov / np.outer(d, d)
            for i in range(n):
                for j in range(i + 1, n):
                    if abs(corr[i, j]) > 0.995:
                        warnings.append(f"{names[i]} and {names[j]} are nearly degenerate in these data "
                                        f"(correlation {corr[i, j]:+.4f})")
    if not converged:
        warnings.append(f"the fit did not converge in {iterations} iterations")
    fixed_f = {k: float(np.asarray(v)) for k, v in fixed.items() if np.ndim(v) == 0}
    return FitResult(names, values, stderr, cov, loss, iterations, converged, r, jac, m, warnings, history, fixed_f)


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
    for s in series:
        t, u = np.asarray(s["t_s"], float), np.asarray(s["u_top_m_s"], float)
        ok = np.isfinite(t) & np.isfinite(u) & (t > 0)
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
    from ._checks import check_choice

    check_choice("model", model, MODELS)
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

"""The least-squares core: Levenberg-Marquardt on log-parameters, Gauss-Newton standard errors.

A loss is a sequence of :class:`Term` (vectors of residuals r, the loss 0.5 sum r^2).
:func:`least_squares` works on log-parameters z = log p (so p > 0), takes one jitted step per
iteration (residuals and Jacobian by autodiff, direction, optax update), and reports standard
errors from the Gauss-Newton covariance at the optimum,
cov(p) = s^2 (J^T J)^{-1}, J = dr/dp, s^2 = 2 loss / (m - n) (the residual variance).
The default direction is Levenberg-Marquardt, delta = (J^T J + lam diag J^T J)^{-1} J^T r,
applied through an optax chain (each log-step clipped to [-1, 1] + sgd(1)), so a fit takes a handful of
evaluations; ``optimizer=optax.adam(...)`` gives plain gradient descent on J^T r instead.
The calibration losses (:mod:`granular_jax.calibrate`) and the start/stop angles of
:mod:`granular_jax.debias` are fitted by it.

Information criteria (Gaussian residuals, constants common to every model on the same data
dropped, so only differences mean anything): with ``absolute_sigma`` (the sigma_i are the true
errors) AIC = chi^2 + 2 k, BIC = chi^2 + k ln m; otherwise (the default: the sigma_i are weights
and the error scale is estimated from the residuals, as the standard errors are)
AIC = m ln(chi^2 / m) + 2 k, BIC = m ln(chi^2 / m) + k ln m (k fitted parameters, m residuals).

Forward mode (jacfwd, ``diffrax.ForwardMode``) was measured here: through
``threshold_angle`` it gave d theta_start / d mu_s of 60-80 deg for h = 80-120 d where central
finite differences and reverse mode agree on 52.4, so solve-based terms (``Term.rows``) use
reverse mode, one ``jacrev`` per row under ``lax.map``: the full Jacobian at the cost of one
reverse pass over the batch.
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

from .params import Material, Rheology
from .rheology import Nonlocal

PARAM_NAMES = ("mu_s", "beta", "phi", "A")  # the rheology parameters a fit may name


class StartValueError(ValueError):
    """The model is not finite at the start values: ``values`` (name -> start value) and
    ``rows`` (term name -> the 0-based data rows whose residual or Jacobian is not finite), so a
    caller can name them in its own terms (a file's rows, its start-value flags)."""

    def __init__(self, values: dict, rows: dict):
        self.values, self.rows = dict(values), {k: list(v) for k, v in rows.items()}
        at = ", ".join(f"{k} = {v:.4g}" for k, v in self.values.items())
        where = "; ".join(f"{k} rows {_rows_text(v)}" for k, v in self.rows.items() if v)
        super().__init__(f"the model is not finite at the start values {at}"
                         + (f" ({where}, row 1 the first)" if where else "")
                         + ": give other start values (x0) or leave those rows out")


def check_start(x0: dict | None, what: str = "x0") -> dict:
    """Return ``x0`` (a dict of start values, or {}) after checking each of mu_s, beta, phi, A it
    gives against its documented physical range (:meth:`Rheology.validate`,
    :meth:`Material.validate`, :meth:`Nonlocal.validate`): a one-line ValueError names it."""
    x0 = dict(x0 or {})
    unknown = [k for k in x0 if k not in PARAM_NAMES]
    if unknown:
        raise ValueError(f"{what}: unknown parameter {unknown[0]!r} (one of {', '.join(PARAM_NAMES)})")
    try:
        if "mu_s" in x0 or "beta" in x0:
            r = Rheology()
            Rheology(mu_s=float(x0.get("mu_s", r.mu_s)), beta=float(x0.get("beta", r.beta))).validate()
        if "phi" in x0:
            Material(phi=float(x0["phi"])).validate()
        if "A" in x0:
            Nonlocal(A=float(x0["A"])).validate()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{what}: {e}") from None
    return x0


def _rows_text(rows, most: int = 8) -> str:
    shown = ", ".join(str(i + 1) for i in rows[:most])
    return shown + (f" and {len(rows) - most} more" if len(rows) > most else "")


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
        # J^T J = 0 (residuals that do not depend on the parameters: e.g. a transient series
        # at rest in the model at these parameters, u = 0 at every time): the damped matrix is
        # then 1e-300 lam in every entry, singular, and the solve gives NaN, which the clip
        # passes on and exp(NaN) reached the solver as "beta must be finite (a traced value)".
        # Fall back to the diagonal (Jacobi) step, 0 for a parameter without gradient; a
        # regular solve is kept bit for bit.
        den = (1.0 + lam) * jnp.diag(a) + lam * 1e-12 * jnp.trace(a)
        jacobi = jnp.where(den > 0, g / jnp.where(den > 0, den, 1.0), 0.0)
        direction = jnp.where(jnp.all(jnp.isfinite(direction)), direction, jacobi)
    else:
        lam = state.lam
        direction = g
    # optax's adam bias correction computes ``decay ** count`` (python float ** int32 step
    # count), which jax_numpy_dtype_promotion='strict' rejects: the mixing is optax's own.
    with jax.numpy_dtype_promotion("standard"):
        updates, opt_state = optimizer.update(direction, state.opt_state, z)
    trial = optax.apply_updates(z, updates)
    finite = jnp.all(jnp.isfinite(trial))  # never hand a non-finite parameter to the model: stay
    trial = jnp.where(finite, trial, z)
    updates = jnp.where(finite, updates, jnp.zeros_like(updates))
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
                raise StartValueError({k: float(x0[k]) for k in names}, _bad_rows(terms, z0, names, fixed))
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


def _bad_rows(terms, z, names, fixed) -> dict:
    """term name -> 0-based data rows whose residuals or Jacobian are not finite at z."""
    out = {}
    for i, t in enumerate(terms):
        r, jac = _evaluate_jit((t,), z, names, fixed)
        bad = ~(np.isfinite(np.asarray(r)) & np.all(np.isfinite(np.asarray(jac)), axis=1))
        if t.rows:
            n_rows = int(jax.tree_util.tree_leaves(t.data)[0].shape[0])
            bad = bad.reshape(n_rows, -1).any(axis=1)
        out[t.name or f"term {i + 1}"] = np.flatnonzero(bad).tolist()
    return out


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
    cond = eig[-1] / max(eig[0], 1e-300) if eig[-1] > 0 else np.inf  # J = 0: nothing is determined
    if m > n:
        s2 = 1.0 if absolute_sigma else 2.0 * loss / (m - n)
    else:
        s2 = 1.0 if absolute_sigma else np.nan
        warnings.append(f"{m} data points for {n} parameters: no residual variance, standard errors are undefined")
    flat = [k for i, k in enumerate(names) if not np.any(jac[:, i] != 0)]
    if flat:
        at = ", ".join(f"{k} = {p[i]:.4g}" for i, k in enumerate(names))
        warnings.append(f"the residuals do not depend on {', '.join(flat)} at {at} (a zero Jacobian: e.g. a "
                        "transient series the model leaves at rest throughout): the fit stayed where it began; "
                        "give other start values or data that flow")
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

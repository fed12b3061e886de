"""Every file the package reads or writes: its columns (units in the names), one reader and
one writer each, and one-line errors that name the file, the row and the column.

CSV tables (extra columns are allowed and kept; empty cells are missing values):

``runs.csv``   one row per steady run (DEM or lab flow curves; the steady calibration)
``local.csv``  one row per depth bin of a steady run (the local calibration)
``angles.csv`` one row per start/stop measurement (debias, compare; the DEM's ``dem angles``)
``timeseries.csv`` a DEM run's recorded series (``dem run``; the transient calibration)
``erosion.csv`` one row per open-chute run (``erosion``: theta_start, h_stop of the lab protocol)

JSON documents (non-finite numbers are written as null, never NaN):

``result.json``      one DEM run (``dem run``): parameters, the measured angle or u_top
``calibration.json`` a calibration (``calibrate``): mu_s, beta (phi) with standard errors
``debias.json``      a debias fit (``debias``): mu_s, beta, arctan(mu_s) with standard errors

phi is the continuum's volume fraction: the bulk density rho*phi is the grains' mass per
unit area of the x-z plane divided by rho*d (the slab thickness of a monolayer is d). For
monodisperse discs this is 2/3 of the area fraction (discs -> spheres of the same
diameter), so flowing area fractions near 0.77 give phi near 0.52 (paper Table II).

Readers validate and return dicts of numpy columns (flags as booleans); writers check that
the required columns are present before anything is written (atomically). A damaged file (not
UTF-8 text, a row with fewer or more cells than the header, a missing column, a cell that is not
a number or out of its range) is a one-line ValueError naming the file, the row (row 1: the
first data row) and the column; a row is never dropped without a flag that says so.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from .io import read_csv, read_text, write_csv, write_json
from .protocol import START_THETA0_DEG, STOP_THETA0_DEG

D_DEFAULT = 0.75e-3  # m: Material().d, where a table gives no grain size
PHI_DEFAULT = 0.52  # Material().phi, where a table gives no solid fraction


@dataclasses.dataclass(frozen=True)
class Column:
    """One column: name (with its unit suffix), meaning, kind (float, bool, str)."""

    name: str
    doc: str
    kind: str = "float"


@dataclasses.dataclass(frozen=True)
class Table:
    """A CSV table's schema: its required and optional columns."""

    file: str
    required: tuple
    optional: tuple = ()

    @property
    def names(self) -> tuple:
        return tuple(c.name for c in self.required)

    def describe(self) -> str:
        lines = [self.file + ":"]
        for c in self.required:
            lines.append(f"    {c.name:15s} {c.doc}")
        for c in self.optional:
            lines.append(f"    {c.name:15s} (optional) {c.doc}")
        return "\n".join(lines)


RUNS = Table("runs.csv", (
    Column("angle_deg", "slope inclination theta [deg], in (-90, 90)"),
    Column("h_over_d", "layer thickness h / d [-], > 0"),
    Column("d_m", "mean grain diameter d [m], > 0"),
    Column("u_top_m_s", "time-averaged surface velocity u_top [m/s], finite and >= 0 on steady rows (0: at rest, "
                        "not used)"),
    Column("u_top_std_m_s", "its spread over the averaging window [m/s], >= 0 (empty: the relative error)"),
    Column("phi", "3D-equivalent solid volume fraction [-], in (0, 1) (empty: 0.52)"),
    Column("steady", "whether the run reached steady state (true/false, 1/0)", "bool"),
), (
    Column("run", "run identifier (matches local.csv's run)", "str"),
    Column("mu_minus_tan", "bulk mu - tan(theta) of the run (momentum balance: 0 when steady)"),
    Column("steady_momentum", "steady and |mu_minus_tan| < 0.005 (the momentum-balance test)", "bool"),
))
LOCAL = Table("local.csv", (
    Column("run", "run identifier (matches runs.csv's run)", "str"),
    Column("z_over_d", "height of the bin above the base / d [-]"),
    Column("I", "local inertial number |du/dz| d sqrt(rho / sigma_zz) (eq 5) [-], finite and >= 0 (bins of "
                "unsteady runs: any)"),
    Column("mu", "local friction sigma_xz / sigma_zz [-], finite (bins of unsteady runs: any)"),
    Column("phi", "local 3D-equivalent solid fraction [-]"),
), (
    Column("steady", "whether its run was steady: bins of unsteady runs are left out", "bool"),
))
ANGLES = Table("angles.csv", (
    Column("protocol", "start or stop", "str"),
    Column("rate_deg_s", "|theta_dot| [deg/s], > 0 (a magnitude)"),
    Column("theta_deg", "measured theta_start / theta_stop [deg], in (-90, 90)"),
), (
    Column("h_m", "layer thickness [m] (or h_over_d with d_m)"),
    Column("h_over_d", "layer thickness / d [-] (with d_m)"),
    Column("d_m", "grain diameter [m] (default 7.5e-4)"),
    Column("u_t_m_s", "detection velocity [m/s]: required > 0 on start rows; stop rows default 0 (arrest)"),
    Column("theta_std_deg", "its standard deviation [deg], > 0 (weights; default 1)"),
    Column("phi", "solid fraction (default 0.52)"),
    Column("theta0_deg", "initial angle of the ramp [deg] (default 8 start, 24 stop)"),
    Column("packing", "packing index: a start and a stop row of one packing, h and rate pair up in the "
                      "apparent hysteresis (empty: not paired)"),
))
TIMESERIES = Table("timeseries.csv", (
    Column("t_s", "time since the stage began [s]"),
    Column("theta_deg", "slope inclination [deg]"),
    Column("u_top_m_s", "surface velocity u_top [m/s]"),
), (
    Column("ke_j", "kinetic energy of the mobile grains (per slab of thickness d) [J]"),
    Column("n_sliding", "contacts at the Coulomb limit [-]"),
    Column("z_max_m", "highest grain centre [m]"),
))
EROSION = Table("erosion.csv", (
    Column("h_start_over_d", "layer filled at 14.3 deg, h_start / d [-], > 0"),
    Column("rate_deg_s", "tilt rate |theta_dot| [deg/s], > 0"),
    Column("u_t_m_s", "detection threshold on the camera's surface velocity [m/s], > 0"),
    Column("u_stop_m_s", "end of the run: the camera's surface velocity below this [m/s], > 0"),
    Column("length_m", "chute length L (closed upper end to open lower end) [m]"),
    Column("camera_m", "camera window centre x_c, from the upper end [m]"),
    Column("theta_start_deg", "angle at detection, then held [deg] (empty: not detected)"),
    Column("h_stop_over_d", "mean deposit over the window at t_stop / d [-] (empty: not stopped)"),
    Column("delta_h_over_d", "erosion h_start - h_stop over d [-]"),
    Column("t_start_s", "detection time since the ramp began [s]"),
    Column("t_stop_s", "end of the run since the ramp began [s]"),
    Column("mu_s", "static friction coefficient of the run"),
    Column("beta", "mu(I) slope beta of the run"),
), (
    Column("window_m", "camera window width [m]"),
    Column("phi", "solid fraction"),
    Column("d_m", "grain diameter [m]"),
    Column("theta_start_qs_deg", "without inertia: eq 7 at h_start and u_t [deg]"),
    Column("h_stop_qs_over_d", "without inertia: the kinematic-wave deposit at that angle / d"),
    Column("detected", "the camera saw u_t before the window drained or 80 deg", "bool"),
    Column("stopped", "the camera's velocity fell below u_stop within the hold limit", "bool"),
    Column("outlet", "lower end: free (zero-gradient outflow) or lip (grains fall off)", "str"),
    Column("friction", "basal friction: local (mu(I), mu_s and beta) or pouliquen (Pouliquen-Forterre, the "
                       "columns below; its u_stop_m_s may be 0: the window at rest)", "str"),
    Column("zeta1_deg", "Pouliquen-Forterre zeta1 [deg]"),
    Column("zeta2_deg", "Pouliquen-Forterre zeta2 [deg]"),
    Column("zeta3_deg", "Pouliquen-Forterre zeta3 [deg]"),
    Column("beta_pf", "Pouliquen-Forterre flow-rule slope beta [-]"),
    Column("L_m", "Pouliquen-Forterre length L [m]"),
    Column("gamma", "Pouliquen-Forterre flow-rule offset gamma [-]"),
    Column("kappa", "Pouliquen-Forterre intermediate-branch exponent kappa [-]"),
    Column("reaction_s", "reaction time: the ramp tilts on this long after the threshold is crossed [s]"),
    Column("repeat", "index of the run in its sequence (0: from the filled layer; k: from run k-1's deposit)"),
    Column("h_initial_over_d", "window's mean h when the run's ramp began / d (h_start, or the previous deposit)"),
    Column("theta_threshold_deg", "angle at which the camera crossed u_t [deg] (theta_start_deg: the held angle)"),
    Column("t_hold_s", "time the ramp was stopped, t_start + reaction [s]"),
    Column("u_t_measured_m_s", "camera's surface velocity when the ramp was stopped [m/s] (u_t without reaction)"),
))
EROSION_NUMERIC_OPTIONAL = ("window_m", "theta_start_qs_deg", "h_stop_qs_over_d", "zeta1_deg", "zeta2_deg",
                            "zeta3_deg", "beta_pf", "L_m", "gamma", "kappa", "reaction_s", "repeat",
                            "h_initial_over_d", "theta_threshold_deg", "t_hold_s", "u_t_measured_m_s")
# JSON documents: the keys a reader needs (numbers unless said), everything else is kept
CALIBRATION_KEYS = ("mu_s", "beta")
DEBIAS_KEYS = ("mu_s", "beta", "theta_repose_deg")

RUNS_COLUMNS = RUNS.names
LOCAL_COLUMNS = LOCAL.names
ANGLES_COLUMNS = ANGLES.names
TIMESERIES_COLUMNS = TIMESERIES.names
EROSION_COLUMNS = EROSION.names

_TRUE = {"true", "1", "1.0", "yes", "y", "t"}
_FALSE = {"false", "0", "0.0", "no", "n", "f", ""}


# -------------------------------------------------------------------------------- helpers


def _bad(path, row, name, what) -> ValueError:
    """``path: row R: column what`` (row 1 is the first data row)."""
    where = f"row {row + 1}: " if row is not None else ""
    return ValueError(f"{path}: {where}{name} {what}")


def _bool_column(path, name, col, empty: bool = True) -> np.ndarray:
    """true/false cells as booleans; ``empty``: an empty cell is false (else an error)."""
    out = []
    for i, v in enumerate(np.asarray(col, dtype=object)):
        if (isinstance(v, (float, np.floating)) and not np.isfinite(v)) or (isinstance(v, str) and not v.strip()):
            if not empty:
                raise _bad(path, i, name, "must be true/false, got an empty cell")
            out.append(False)
            continue
        s = str(v).strip().lower()
        if isinstance(v, (float, np.floating, int, np.integer)):
            s = "1" if float(v) != 0 else "0"
        if s in _TRUE:
            out.append(True)
        elif s in _FALSE:
            out.append(False)
        else:
            raise _bad(path, i, name, f"must be true/false, got {v!r}")
    return np.array(out, dtype=bool)


def _numeric(path, cols, names):
    for k in names:
        if k in cols and cols[k].dtype == object:
            bad = next(i for i, v in enumerate(cols[k]) if not _is_number(v))
            raise _bad(path, bad, k, f"must be numeric, got {_show(cols[k][bad])}")


def _is_number(v) -> bool:
    try:
        float(v)
        return True
    except (TypeError, ValueError):
        return False


def _show(v) -> str:
    if isinstance(v, (float, np.floating)):
        return "an empty cell" if not np.isfinite(v) and np.isnan(v) else f"{float(v):g}"
    return repr(v.item() if hasattr(v, "item") else v)


def _where(path, name, values, ok, what):
    """Raise naming the first row where ``ok`` is false."""
    bad = np.flatnonzero(~np.asarray(ok, bool))
    if bad.size:
        raise _bad(path, int(bad[0]), name, f"{what}, got {_show(np.asarray(values)[bad[0]])}")


def _read(path: str, table: Table) -> dict:
    cols = read_csv(path)
    missing = [c for c in table.names if c not in cols]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (required: {', '.join(table.names)})")
    if len(next(iter(cols.values()))) == 0:
        raise ValueError(f"{path}: no rows")
    return cols


def _check_rows(rows, table: Table, what):
    if isinstance(rows, dict):
        keys = set(rows)
    else:
        if not rows:
            raise ValueError(f"{what}: no rows")
        keys = set(rows[0])
    missing = [c for c in table.names if c not in keys]
    if missing:
        raise ValueError(f"{what}: missing column(s) {', '.join(missing)}")


def _write(path, rows, table: Table):
    _check_rows(rows, table, f"{os.path.basename(path)} ({table.file} table)")
    write_csv(path, rows)


# -------------------------------------------------------------------------------- runs.csv


def read_runs(path: str, min_points: int = 1) -> dict:
    """Read and validate ``runs.csv`` (:data:`RUNS`); returns its columns (``steady`` as
    bool) plus ``flowing``: steady & finite & u_top > 0 (the rows a steady calibration uses).

    Raises ValueError naming the file, row and column if a required column is missing or a
    value is out of range, or if fewer than ``min_points`` rows are flowing steady runs.
    """
    cols = _read(path, RUNS)
    _numeric(path, cols, [c for c in RUNS_COLUMNS if c != "steady"] + ["mu_minus_tan"])
    cols["steady"] = _bool_column(path, "steady", cols["steady"], empty=False)
    for k in ("h_over_d", "d_m"):
        v = cols[k]
        _where(path, k, v, np.isfinite(v) & (v > 0), "must be finite and > 0")
    a = cols["angle_deg"]
    _where(path, "angle_deg", a, np.isfinite(a) & (np.abs(a) < 90), "must be in (-90, 90) deg")
    phi = cols["phi"]
    _where(path, "phi", phi, ~np.isfinite(phi) | ((phi > 0) & (phi < 1)),
           "must be in (0, 1) (empty cells take the default)")
    u = cols["u_top_m_s"]
    steady = cols["steady"]
    _where(path, "u_top_m_s", u, ~steady | (np.isfinite(u) & (u >= 0)),
           "must be finite and >= 0 on a steady row (0: at rest, not used; steady false leaves a run out)")
    s = cols["u_top_std_m_s"]
    _where(path, "u_top_std_m_s", s, ~np.isfinite(s) | (s >= 0), "must be >= 0 (empty: a relative error)")
    _where(path, "u_top_std_m_s", s, ~steady | ~np.isinf(s), "must be finite or empty")
    flowing = steady & np.isfinite(u) & (u > 0)
    cols["flowing"] = flowing
    nflow = int(flowing.sum())
    if nflow == 0:
        raise ValueError(f"{path}: no flowing steady runs (steady true and u_top_m_s > 0)")
    if nflow < min_points:
        raise ValueError(f"{path}: {nflow} flowing steady run(s), fewer than the {min_points} parameters to fit")
    return cols


def write_runs(path: str, rows) -> None:
    """Write ``runs.csv`` from a list of row dicts or a dict of columns (atomic)."""
    _write(path, rows, RUNS)


def steady_data(runs: dict, d_default=D_DEFAULT, phi_default=PHI_DEFAULT) -> dict:
    """The flowing steady rows of :func:`read_runs` as the steady calibration's data:
    angle_deg, h_m, u_top_m_s, d_m, phi, sigma (= u_top_std_m_s) and ``rows`` (their indices)."""
    rows = np.flatnonzero(runs["flowing"])
    d = np.where(np.isfinite(runs["d_m"]), runs["d_m"], d_default)[rows]
    phi = np.where(np.isfinite(runs["phi"]), runs["phi"], phi_default)[rows]
    return dict(angle_deg=runs["angle_deg"][rows], h_m=runs["h_over_d"][rows] * d, u_top_m_s=runs["u_top_m_s"][rows],
                d_m=d, phi=phi, sigma=runs["u_top_std_m_s"][rows], rows=rows)


# -------------------------------------------------------------------------------- local.csv


def read_local(path: str, min_points: int = 1) -> dict:
    """Read and validate ``local.csv`` (:data:`LOCAL`); returns its columns plus ``valid``:
    finite I >= 0 and finite mu, and steady where the table has a ``steady`` column (the bins
    a local calibration uses)."""
    cols = _read(path, LOCAL)
    _numeric(path, cols, ("z_over_d", "I", "mu", "phi"))
    used = np.ones(len(cols["I"]), bool)
    if "steady" in cols:
        cols["steady"] = _bool_column(path, "steady", cols["steady"], empty=False)
        used = cols["steady"]
    why = " on a bin of a steady run (steady false leaves it out)" if "steady" in cols else ""
    _where(path, "I", cols["I"], ~used | (np.isfinite(cols["I"]) & (cols["I"] >= 0)), f"must be finite and >= 0{why}")
    _where(path, "mu", cols["mu"], ~used | np.isfinite(cols["mu"]), f"must be finite{why}")
    valid = np.isfinite(cols["I"]) & np.isfinite(cols["mu"]) & (cols["I"] >= 0) & used
    cols["valid"] = valid
    n = int(valid.sum())
    if n == 0:
        raise ValueError(f"{path}: no depth bins with finite I >= 0 and mu"
                         + (" from steady runs" if "steady" in cols else ""))
    if n < min_points:
        raise ValueError(f"{path}: {n} valid depth bin(s), fewer than the {min_points} parameters to fit")
    return cols


def write_local(path: str, rows) -> None:
    """Write ``local.csv`` from a list of row dicts or a dict of columns (atomic); an empty
    list writes the header only (no flowing run)."""
    if isinstance(rows, list) and not rows:
        write_csv(path, {k: [] for k in LOCAL_COLUMNS})
        return
    _write(path, rows, LOCAL)


# -------------------------------------------------------------------------------- angles.csv


def _col(cols, name, n, default=np.nan):
    return np.asarray(cols[name], dtype=float) if name in cols else np.full(n, default, dtype=float)


def validate_angles(cols: dict, source: str = "angles") -> dict:
    """Check a dict of angles.csv columns (:data:`ANGLES`) and return the normalised
    measurement table: h_m, d_m, rate_deg_s, is_stop, theta_deg, u_t_m_s, theta_std_deg, phi,
    theta0_deg, packing (NaN where not given) (numpy arrays, SI and degrees). Raises one-line
    ValueError naming the row."""
    missing = [c for c in ANGLES_COLUMNS if c not in cols]
    if "h_m" not in cols and not ("h_over_d" in cols and "d_m" in cols):
        missing.append("h_m (or h_over_d and d_m)")
    if missing:
        raise ValueError(f"{source}: missing column(s) {', '.join(missing)}")
    n = len(cols["protocol"])
    if n == 0:
        raise ValueError(f"{source}: no rows")
    prot = np.array([str(p).strip().lower() for p in cols["protocol"]])
    _where(source, "protocol", np.asarray(cols["protocol"]), np.isin(prot, ("start", "stop")),
           "must be start or stop")
    cols = {k: np.asarray(v) for k, v in cols.items()}
    _numeric(source, cols, ("rate_deg_s", "theta_deg", "h_m", "h_over_d", "d_m", "u_t_m_s", "theta_std_deg", "phi",
                            "theta0_deg", "packing"))
    d = _col(cols, "d_m", n, D_DEFAULT)
    d = np.where(np.isfinite(d), d, D_DEFAULT)
    _where(source, "d_m", d, d > 0, "must be > 0")
    h = _col(cols, "h_m", n) if "h_m" in cols else _col(cols, "h_over_d", n) * d
    bad = np.flatnonzero(~(np.isfinite(h) & (h > 0)))
    if bad.size:
        raise ValueError(f"{source}: row {bad[0] + 1}: thickness must be finite and > 0 (column "
                         f"{'h_m' if 'h_m' in cols else 'h_over_d'!r}), got {_show(h[bad[0]])}")
    rate = _col(cols, "rate_deg_s", n)
    _where(source, "rate_deg_s", rate, np.isfinite(rate) & (rate > 0), "must be finite and > 0 (a magnitude)")
    theta = _col(cols, "theta_deg", n)
    _where(source, "theta_deg", theta, np.isfinite(theta) & (np.abs(theta) < 90), "must be in (-90, 90) deg")
    is_stop = prot == "stop"
    ut = _col(cols, "u_t_m_s", n)
    if np.any(~is_stop) and "u_t_m_s" not in cols:
        raise ValueError(f"{source}: start rows need column 'u_t_m_s' (the detection velocity [m/s])")
    bad = np.flatnonzero(~is_stop & ~(ut > 0))
    if bad.size:
        raise ValueError(f"{source}: row {bad[0] + 1}: start rows need u_t_m_s > 0 (the detection velocity [m/s]), "
                         f"got {_show(ut[bad[0]])}")
    ut = np.where(is_stop & ~np.isfinite(ut), 0.0, ut)
    _where(source, "u_t_m_s", ut, ut >= 0, "must be >= 0")
    sd = _col(cols, "theta_std_deg", n)
    _where(source, "theta_std_deg", sd, ~np.isfinite(sd) | (sd > 0), "must be > 0 (empty cells mean 1 deg)")
    sd = np.where(np.isfinite(sd), sd, 1.0)
    phi = _col(cols, "phi", n, PHI_DEFAULT)
    _where(source, "phi", phi, ~np.isfinite(phi) | ((phi > 0) & (phi < 1)), "must be in (0, 1)")
    phi = np.where(np.isfinite(phi), phi, PHI_DEFAULT)
    th0 = _col(cols, "theta0_deg", n)
    th0 = np.where(np.isfinite(th0), th0, np.where(is_stop, STOP_THETA0_DEG, START_THETA0_DEG))
    _where(source, "theta0_deg", th0, np.abs(th0) < 90, "must be in (-90, 90) deg")
    bad = np.flatnonzero(np.where(is_stop, theta > th0, theta < th0))
    if bad.size:  # no ramp of the row's protocol passes through its angle: nothing could fit it
        i = int(bad[0])
        raise ValueError(f"{source}: row {i + 1}: theta_deg {theta[i]:g} is "
                         f"{'above' if is_stop[i] else 'below'} the ramp's initial angle theta0_deg {th0[i]:g} "
                         f"(a {'stop ramp decreases' if is_stop[i] else 'start ramp increases'} from it"
                         f"{'' if 'theta0_deg' in cols else '; the default for ' + prot[i] + ' rows'})")
    return dict(h_m=h, d_m=d, rate_deg_s=rate, is_stop=is_stop, theta_deg=theta, u_t_m_s=ut, theta_std_deg=sd,
                phi=phi, theta0_deg=th0, packing=_col(cols, "packing", n))


def read_angles(path: str) -> dict:
    """Read and validate angles.csv (:data:`ANGLES`); see :func:`validate_angles`."""
    return validate_angles(read_csv(path), path)


def write_angles(path: str, rows) -> None:
    """Write angles.csv (atomic); the written table is validated with :func:`validate_angles`
    before it replaces ``path``, so a file that would not read back is never left behind."""
    _check_rows(rows, ANGLES, os.path.basename(path))
    tmp = os.path.join(os.path.dirname(os.path.abspath(path)), "." + os.path.basename(path) + ".check.csv")
    try:
        write_csv(tmp, rows)
        validate_angles(read_csv(tmp), os.path.basename(path))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# -------------------------------------------------------------------------------- timeseries.csv


def read_timeseries(path: str) -> dict:
    """Read and validate a DEM run's timeseries.csv (:data:`TIMESERIES`): numeric columns,
    at least 2 rows, t_s increasing."""
    cols = _read(path, TIMESERIES)
    _numeric(path, cols, TIMESERIES_COLUMNS + ("ke_j", "n_sliding", "z_max_m"))
    if len(cols["t_s"]) < 2:
        raise ValueError(f"{path}: needs at least 2 rows")
    for k in TIMESERIES_COLUMNS:
        _where(path, k, cols[k], np.isfinite(cols[k]), "must be finite")
    t = cols["t_s"]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise _bad(path, int(bad[0]) + 1, "t_s", f"must increase, got {_show(t[bad[0] + 1])} after {_show(t[bad[0]])}")
    return cols


def write_timeseries(path: str, series: dict) -> None:
    """Write timeseries.csv from a dict of columns named as :data:`TIMESERIES` (atomic)."""
    _write(path, series, TIMESERIES)


def read_transient_series(path: str, d_default: float = D_DEFAULT) -> dict:
    """A DEM run's ``timeseries.csv`` and the ``result.json`` beside it (protocol, rate, h, d,
    phi) as a series of :func:`granular_jax.calibrate.transient_term`: t_s [s], u_top_m_s [m/s],
    h_m [m], protocol, rate_deg_s, theta0_deg, d_m [m] (``d_default`` where the run gives none)
    and phi where the run gives one. The ramp's initial angle is the series' own:
    theta0 = theta(t_0) -/+ rate t_0."""
    series = read_timeseries(path)
    res_path = os.path.join(os.path.dirname(path), "result.json")
    if not os.path.isfile(res_path):
        raise ValueError(f"timeseries: {res_path}: no result.json beside the series (protocol, rate, h)")
    res = read_result(res_path)
    par = res["parameters"]
    prot = par.get("protocol")
    if prot not in ("start", "stop"):
        raise ValueError(f"{res_path}: parameters.protocol must be start or stop, got {prot!r}")
    rate = par.get("rate_deg_s")
    if not _json_number(rate):
        raise ValueError(f"{res_path}: parameters.rate_deg_s must be a number, got {_short(rate)}")
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"{res_path}: parameters.rate_deg_s must be finite and > 0, got {rate!r}")
    pm = res.get("packing_meta") or {}
    h = pm.get("h", par.get("h_over_d"))
    if not _json_number(h) or not (math.isfinite(h) and h > 0):
        raise ValueError(f"{res_path}: no layer thickness h (packing_meta.h, in d, finite and > 0), got {_short(h)}")
    grains = pm.get("material") or {}
    if not isinstance(grains, dict):
        raise ValueError(f"{res_path}: packing_meta.material must be an object, got {_short(grains)}")
    d = grains.get("d", d_default)
    if not _json_number(d) or not (math.isfinite(d) and d > 0):
        raise ValueError(f"{res_path}: packing_meta.material.d must be a number > 0 [m], got {_short(d)}")
    d = float(d)
    phi = grains.get("phi")
    t, theta = series["t_s"], series["theta_deg"]
    sign = 1.0 if prot == "start" else -1.0
    s = dict(t_s=t, u_top_m_s=series["u_top_m_s"], h_m=float(h) * d, protocol=prot, rate_deg_s=float(rate),
             theta0_deg=float(theta[0] - sign * rate * t[0]), d_m=d)
    if isinstance(phi, (int, float)) and 0 < phi < 1:
        s["phi"] = float(phi)
    return s


# -------------------------------------------------------------------------------- erosion.csv


def read_erosion(path: str) -> dict:
    """Read and validate erosion.csv (:data:`EROSION`): numeric columns, positive inputs (u_stop
    may be 0 on ``friction = pouliquen`` rows), ``detected`` / ``stopped`` as bool where present."""
    cols = _read(path, EROSION)
    _numeric(path, cols, list(EROSION_COLUMNS) + list(EROSION_NUMERIC_OPTIONAL))
    pf = np.asarray(cols["friction"], dtype=str) == "pouliquen" if "friction" in cols else np.zeros(
        len(cols["u_stop_m_s"]), bool)
    for k in ("h_start_over_d", "rate_deg_s", "u_t_m_s", "u_stop_m_s", "length_m", "camera_m"):
        if k == "u_stop_m_s":  # 0 (rest) is a threshold of the Pouliquen-Forterre law, whose layers stop
            v = cols[k]
            _where(path, k, v, np.isfinite(v) & ((v > 0) | (pf & (v == 0))),
                   "must be finite and > 0 (>= 0 on friction=pouliquen rows)")
            continue
        _where(path, k, cols[k], np.isfinite(cols[k]) & (cols[k] > 0), "must be finite and > 0")
    for k in ("detected", "stopped"):
        if k in cols:
            cols[k] = _bool_column(path, k, cols[k])
    return cols


def write_erosion(path: str, rows) -> None:
    """Write erosion.csv from a dict of columns or a list of rows (atomic)."""
    _write(path, rows, EROSION)


# -------------------------------------------------------------------------------- JSON


def read_json(path: str, required=(), what: str = "") -> dict:
    """Read a JSON object and check that ``required`` keys hold numbers (one-line errors)."""
    if not os.path.exists(path):
        raise ValueError(f"{what + ': ' if what else ''}{path}: no such file")
    text = read_text(path, "JSON file")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise ValueError(f"{path}: not valid JSON (nested too deep)") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a JSON object")
    for k in required:
        if k not in obj:
            raise ValueError(f"{path}: key {k!r} is missing (a number)")
        if not _json_number(obj.get(k)):
            raise ValueError(f"{path}: key {k!r} must be a number, got {_short(obj.get(k))}")
    return obj


def _json_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def read_result(path: str) -> dict:
    """A DEM run's result.json: ``parameters`` (protocol, rate_deg_s, threshold_m_s,
    angle_deg, ...), the measured angle or u_top, ``packing_meta`` (h, material, ...)."""
    res = read_json(path)
    if not isinstance(res.get("parameters"), dict):
        raise ValueError(f"{path}: key 'parameters' must be an object (not a DEM result.json)")
    return res


def write_result(path: str, result: dict) -> None:
    if not isinstance(result.get("parameters"), dict):
        raise ValueError("result.json: needs a 'parameters' object")
    write_json(path, result)


def read_calibration(path: str) -> dict:
    """calibration.json: mu_s, beta (numbers; phi when fitted; A, t0, g_min of a nonlocal fit)
    and their standard errors. Each parameter is checked against its documented physical range
    (:meth:`granular_jax.params.Rheology.validate`, :meth:`~granular_jax.params.Material.validate`,
    :meth:`granular_jax.rheology.Nonlocal.validate`): a ValueError names the file, the key and
    the range."""
    from .params import Material, Rheology  # noqa: PLC0415 (params imports nothing of tables)
    from .rheology import Nonlocal  # noqa: PLC0415

    cal = read_json(path, CALIBRATION_KEYS, "calibration")
    for k in ("phi", "A", "t0", "g_min"):
        if cal.get(k) is not None and not _json_number(cal[k]):
            raise ValueError(f"{path}: key {k!r} must be a number, got {_short(cal[k])}")
    try:
        for k in CALIBRATION_KEYS:
            if not math.isfinite(cal[k]):
                raise ValueError(f"{k} must be finite, got {cal[k]!r}")
        Rheology(mu_s=float(cal["mu_s"]), beta=float(cal["beta"])).validate()
        if cal.get("phi") is not None:
            Material(phi=float(cal["phi"])).validate()
        ngf = {k: float(cal[k]) for k in ("A", "t0", "g_min") if cal.get(k) is not None}
        if ngf:
            Nonlocal(mu_s=float(cal["mu_s"]), beta=float(cal["beta"]), **ngf).validate()
    except (ValueError, OverflowError) as e:
        raise ValueError(f"{path}: key {e}") from None
    return cal


def write_calibration(path: str, cal: dict) -> None:
    for k in CALIBRATION_KEYS:
        if k not in cal:
            raise ValueError(f"calibration.json: missing key {k!r}")
    write_json(path, cal)


def write_debias(path: str, summary: dict) -> None:
    for k in DEBIAS_KEYS:
        if k not in summary:
            raise ValueError(f"debias.json: missing key {k!r}")
    write_json(path, summary)


# -------------------------------------------------------------------------------- lab runs (erosion-fit)

LAB_RUNS = Table("runs.csv (lab runs of the open chute: erosion-fit)", (
    Column("rate_deg_s", "tilt rate |theta_dot| [deg/s], > 0"),
    Column("u_t_m_s", "detection threshold on the camera's surface velocity [m/s], > 0"),
    Column("theta_start_deg", "measured angle at which the ramp was held [deg], above theta0 and below 80"),
), (
    Column("h_start_m", "layer filled at theta0 [m] (or h_start_over_d with d_m)"),
    Column("h_start_over_d", "layer filled at theta0 / d [-] (with d_m)"),
    Column("h_stop_m", "measured deposit at the camera [m] (or h_stop_over_d with d_m), > 0 and below h_start"),
    Column("h_stop_over_d", "measured deposit / d [-] (with d_m)"),
    Column("d_m", "grain diameter [m], > 0 (needed by the _over_d columns; default 7.5e-4)"),
    Column("theta_start_std_deg", "standard deviation of theta_start [deg], > 0 (weights; all rows or none)"),
    Column("h_stop_std_m", "standard deviation of h_stop [m], > 0 (or h_stop_std_over_d; all rows or none)"),
    Column("h_stop_std_over_d", "standard deviation of h_stop / d [-], > 0"),
    Column("reaction_s", "reaction time: the ramp tilts on this long after u_t is seen [s], >= 0 (default 0)"),
    Column("u_stop_m_s", "end of the run: the camera's velocity below this [m/s], >= 0 and < u_t (default: the "
                         "command's --u-stop)"),
    Column("theta0_deg", "filling angle [deg] (default 14.3, the paper's)"),
))
LAB_RUNS_COLUMNS = LAB_RUNS.names


def _one_of(cols, path, a, b, what):
    """The name of the column that gives ``what``: ``a`` (SI) or ``b`` (over d); exactly one."""
    if a in cols and b in cols:
        raise ValueError(f"{path}: give {what} as {a} or {b}, not both")
    if a not in cols and b not in cols:
        raise ValueError(f"{path}: missing column {a} (or {b} with d_m): the {what}")
    return a if a in cols else b


def read_lab_runs(path: str, u_stop_default: float | None = None, theta0_default: float = 14.3) -> dict:
    """Read and validate a lab ``runs.csv`` of the open chute (:data:`LAB_RUNS`, one row per run,
    for ``erosion-fit``) and return its normalised columns (numpy, SI and degrees): h_start_m,
    h_stop_m, d_m, rate_deg_s, u_t_m_s, theta_start_deg, theta0_deg, reaction_s, u_stop_m_s
    (``u_stop_default`` where the file gives none), theta_start_std_deg and h_stop_std_m (NaN
    where the file gives none), and ``weighted``: whether both std columns were given.

    A one-line ValueError names the file, the row (row 1: the first data row) and the column: a
    missing column, a cell that is not a number, a value out of its range (h_stop must be below
    h_start, u_stop below u_t, theta_start above theta0), a std column filled on some rows only."""
    cols = _read(path, LAB_RUNS)
    n = len(cols["rate_deg_s"])
    _numeric(path, cols, [c.name for c in LAB_RUNS.required + LAB_RUNS.optional])
    d = _col(cols, "d_m", n, D_DEFAULT)
    _where(path, "d_m", d, ~np.isfinite(d) | (d > 0), "must be > 0 (empty: 7.5e-4 m)")
    d = np.where(np.isfinite(d), d, D_DEFAULT)
    out = dict(d_m=d)
    for key, si, rel in (("h_start_m", "h_start_m", "h_start_over_d"), ("h_stop_m", "h_stop_m", "h_stop_over_d")):
        name = _one_of(cols, path, si, rel, key[:-2])
        v = cols[name]
        _where(path, name, v, np.isfinite(v) & (v > 0), "must be finite and > 0")
        out[key] = v if name == si else v * d
    bad = np.flatnonzero(out["h_stop_m"] >= out["h_start_m"])
    if bad.size:
        i = int(bad[0])
        raise _bad(path, i, "h_stop", f"must be below h_start (the run erodes the filled layer), got h_stop = "
                   f"{out['h_stop_m'][i] / d[i]:.4g} d >= h_start = {out['h_start_m'][i] / d[i]:.4g} d")
    for k in ("rate_deg_s", "u_t_m_s"):
        _where(path, k, cols[k], np.isfinite(cols[k]) & (cols[k] > 0), "must be finite and > 0")
        out[k] = cols[k]
    th0 = _col(cols, "theta0_deg", n, theta0_default)
    th0 = np.where(np.isfinite(th0), th0, theta0_default)
    _where(path, "theta0_deg", th0, (th0 > 0) & (th0 < 80), "must be in (0, 80) deg")
    th = cols["theta_start_deg"]
    _where(path, "theta_start_deg", th, np.isfinite(th) & (th > th0) & (th < 80),
           "must be finite, above the filling angle theta0_deg and below 80 deg (the ramp tilts up from theta0)")
    out.update(theta_start_deg=th, theta0_deg=th0)
    react = _col(cols, "reaction_s", n, 0.0)
    react = np.where(np.isfinite(react), react, 0.0)
    _where(path, "reaction_s", react, (react >= 0) & (react <= 60), "must be in [0, 60] s (empty: 0)")
    out["reaction_s"] = react
    us = _col(cols, "u_stop_m_s", n, np.nan)
    if u_stop_default is not None:
        us = np.where(np.isfinite(us), us, u_stop_default)
    _where(path, "u_stop_m_s", us, np.isfinite(us) & (us >= 0) & (us < out["u_t_m_s"]),
           "must be >= 0 and below u_t_m_s (the run ends when the flow slows)")
    out["u_stop_m_s"] = us
    sd = _col(cols, "theta_start_std_deg", n)
    if "h_stop_std_m" in cols or "h_stop_std_over_d" in cols:
        name = _one_of(cols, path, "h_stop_std_m", "h_stop_std_over_d", "h_stop std")
        hs = cols[name] if name == "h_stop_std_m" else cols[name] * d
    else:
        name, hs = "h_stop_std_m", np.full(n, np.nan)
    for k, v in (("theta_start_std_deg", sd), (name, hs)):
        given = np.isfinite(v)
        if given.any() and not given.all():
            raise _bad(path, int(np.flatnonzero(~given)[0]), k, "is empty: give the std on every row or on none")
        _where(path, k, v, ~given | (v > 0), "must be > 0")
    if np.isfinite(sd).all() != np.isfinite(hs).all():
        missing = "h_stop_std_m (or h_stop_std_over_d)" if np.isfinite(sd).all() else "theta_start_std_deg"
        raise ValueError(f"{path}: missing column {missing}: give both std columns or neither (the two residuals "
                         "must be weighted alike)")
    out.update(theta_start_std_deg=sd, h_stop_std_m=hs, weighted=bool(np.isfinite(sd).all()))
    return out

"""Flow-curve tables: the interface between DEM (or lab) flow curves and calibration.

Two CSV tables, units in the column names, extra columns allowed:

``runs.csv`` (one row per steady run), required columns :data:`RUNS_COLUMNS`:

    angle_deg      slope inclination theta [deg]
    h_over_d       layer thickness h / d [-]
    d_m            mean grain diameter d [m]
    u_top_m_s      time-averaged surface velocity u_top [m/s]
    u_top_std_m_s  its spread (standard deviation over the averaging window) [m/s]
    phi            3D-equivalent solid volume fraction [-] (see below)
    steady         true/false (or 1/0): whether the run reached steady state

Optional: ``run`` (an identifier, integer or string) and anything else.

``local.csv`` (one row per depth bin of a run), required columns :data:`LOCAL_COLUMNS`:

    run      the run identifier (matches ``runs.csv``'s ``run`` when both are given)
    z_over_d height of the bin above the base / d [-]
    I        local inertial number I = |du/dz| d sqrt(rho / sigma_zz) (eq 5) [-]
    mu       local friction sigma_xz / sigma_zz [-]
    phi      local 3D-equivalent solid fraction [-]

Optional: ``steady`` (true/false): bins of runs that did not reach steady state are then
left out of a local calibration, as their runs are left out of a steady one.

phi is the continuum's volume fraction: the bulk density rho*phi is the grains' mass per
unit area of the x-z plane divided by rho*d (the slab thickness of a monolayer is d). For
monodisperse discs this is 2/3 of the area fraction (discs -> spheres of the same
diameter), so flowing area fractions near 0.77 give phi near 0.52 (paper Table II).

Readers validate and return dicts of numpy columns; the flags ``steady`` are booleans.
Every problem raises one-line ``ValueError`` naming the file and the column.
"""

from __future__ import annotations

import os

import numpy as np

from .io import read_csv, write_csv

RUNS_COLUMNS = ("angle_deg", "h_over_d", "d_m", "u_top_m_s", "u_top_std_m_s", "phi", "steady")
LOCAL_COLUMNS = ("run", "z_over_d", "I", "mu", "phi")

_TRUE = {"true", "1", "1.0", "yes", "y", "t"}
_FALSE = {"false", "0", "0.0", "no", "n", "f", ""}


def _bool_column(path, name, col) -> np.ndarray:
    out = []
    for v in np.asarray(col, dtype=object):
        if isinstance(v, (float, np.floating)) and not np.isfinite(v):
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
            raise ValueError(f"{path}: column {name!r} must be true/false, got {v!r}")
    return np.array(out, dtype=bool)


def _read(path: str, required) -> dict:
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    cols = read_csv(path)
    missing = [c for c in required if c not in cols]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)} (required: {', '.join(required)})")
    if len(next(iter(cols.values()))) == 0:
        raise ValueError(f"{path}: no rows")
    return cols


def _numeric(path, cols, names):
    for k in names:
        if cols[k].dtype == object:
            raise ValueError(f"{path}: column {k!r} must be numeric")


def read_runs(path: str, min_points: int = 1) -> dict:
    """Read and validate ``runs.csv``; returns its columns (``steady`` as bool) plus
    ``flowing``: steady & finite & u_top > 0 (the rows a steady calibration uses).

    Raises ValueError if a required column is missing, a value is out of range, or fewer
    than ``min_points`` rows are flowing steady runs.
    """
    cols = _read(path, RUNS_COLUMNS)
    _numeric(path, cols, [c for c in RUNS_COLUMNS if c != "steady"])
    cols["steady"] = _bool_column(path, "steady", cols["steady"])
    for k in ("h_over_d", "d_m"):
        v = cols[k]
        if np.any(~np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"{path}: column {k!r} must be finite and > 0")
    a = cols["angle_deg"]
    if np.any(~np.isfinite(a)) or np.any(np.abs(a) >= 90):
        raise ValueError(f"{path}: column 'angle_deg' must be in (-90, 90) deg")
    phi = cols["phi"]
    if np.any(np.isfinite(phi) & ((phi <= 0) | (phi >= 1))):
        raise ValueError(f"{path}: column 'phi' must be in (0, 1) (empty cells take the default)")
    u = cols["u_top_m_s"]
    flowing = cols["steady"] & np.isfinite(u) & (u > 0)
    cols["flowing"] = flowing
    nflow = int(flowing.sum())
    if nflow == 0:
        raise ValueError(f"{path}: no flowing steady runs (steady true and u_top_m_s > 0)")
    if nflow < min_points:
        raise ValueError(f"{path}: {nflow} flowing steady run(s), fewer than the {min_points} parameters to fit")
    return cols


def read_local(path: str, min_points: int = 1) -> dict:
    """Read and validate ``local.csv``; returns its columns plus ``valid``: finite I >= 0
    and finite mu, and steady where the table has a ``steady`` column (the bins a local
    calibration uses)."""
    cols = _read(path, LOCAL_COLUMNS)
    _numeric(path, cols, ("z_over_d", "I", "mu", "phi"))
    valid = np.isfinite(cols["I"]) & np.isfinite(cols["mu"]) & (cols["I"] >= 0)
    if "steady" in cols:
        cols["steady"] = _bool_column(path, "steady", cols["steady"])
        valid &= cols["steady"]
    cols["valid"] = valid
    n = int(valid.sum())
    if n == 0:
        raise ValueError(f"{path}: no depth bins with finite I >= 0 and mu"
                         + (" from steady runs" if "steady" in cols else ""))
    if n < min_points:
        raise ValueError(f"{path}: {n} valid depth bin(s), fewer than the {min_points} parameters to fit")
    return cols


def _check_rows(rows, required, what):
    if isinstance(rows, dict):
        keys = set(rows)
    else:
        if not rows:
            raise ValueError(f"{what}: no rows")
        keys = set(rows[0])
    missing = [c for c in required if c not in keys]
    if missing:
        raise ValueError(f"{what}: missing column(s) {', '.join(missing)}")


def write_runs(path: str, rows) -> None:
    """Write ``runs.csv`` from a list of row dicts or a dict of columns (atomic)."""
    _check_rows(rows, RUNS_COLUMNS, "runs table")
    write_csv(path, rows)


def write_local(path: str, rows) -> None:
    """Write ``local.csv`` from a list of row dicts or a dict of columns (atomic)."""
    _check_rows(rows, LOCAL_COLUMNS, "local table")
    write_csv(path, rows)

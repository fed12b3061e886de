"""Files others can open: CSV, JSON and netCDF, each written atomically.

Every writer writes to a temporary file beside the target and renames it into place, so
an interrupted run never leaves a half-written file.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile

import numpy as np


def atomic_write(path: str, write) -> None:
    """Call ``write(tmp_path)``, then rename onto ``path`` (a crash leaves the old file)."""
    d = os.path.dirname(os.path.abspath(path)) or "."
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp_", suffix=os.path.splitext(path)[1])
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are for others to open
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _cell(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{float(v):.10g}"
    return str(v)


def write_csv(path: str, rows: list[dict] | dict) -> None:
    """Write a table: a list of row dicts (the columns: every key of any row, in order of first
    appearance; a row without one leaves its cell empty), or a dict of equal-length columns.
    Non-finite numbers are written as empty cells (missing), never as NaN."""
    if isinstance(rows, dict):
        keys = list(rows)  # a dict of empty columns still writes its header
        cols = [np.asarray(rows[k]) for k in keys]
        rows = [dict(zip(keys, (c[i] for c in cols))) for i in range(len(cols[0]) if cols else 0)]
    else:
        keys = list(dict.fromkeys(k for r in rows for k in r))

    def w(tmp):
        with open(tmp, "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(keys)
            for r in rows:
                wr.writerow([_cell(r.get(k, "")) for k in keys])

    atomic_write(path, w)


def read_csv(path: str) -> dict:
    """Read a CSV into a dict of numpy columns (float where every cell parses, else str;
    empty cells are NaN in numeric columns)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty file")
    keys = [k.strip() for k in rows[0]]
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    out = {}
    for i, k in enumerate(keys):
        cells = [r[i].strip() if i < len(r) else "" for r in body]
        try:
            out[k] = np.array([float(c) if c else np.nan for c in cells], dtype=float)
        except ValueError:
            out[k] = np.array(cells, dtype=object)
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "__array__"):
        x = np.asarray(x)
        return _jsonable(x.item()) if x.ndim == 0 else [_jsonable(v) for v in x.tolist()]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer, np.bool_)):
        return x.item()
    return x


def write_json(path: str, obj: dict) -> None:
    """Write JSON (non-finite numbers become null)."""

    def w(tmp):
        with open(tmp, "w") as f:
            json.dump(_jsonable(obj), f, indent=2, allow_nan=False)
            f.write("\n")

    atomic_write(path, w)


def write_netcdf(path: str, ds) -> None:
    """Write an ``xarray.Dataset`` to netCDF4 (h5netcdf engine); booleans stored as int8."""
    ds = ds.copy()
    for k in list(ds.data_vars):
        if ds[k].dtype == bool:
            ds[k] = ds[k].astype("int8")
    atomic_write(path, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf"))

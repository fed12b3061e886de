"""Files others can open: CSV, JSON and netCDF, each written atomically.

Every writer writes to a temporary file beside the target and renames it into place, so
an interrupted run never leaves a half-written file.
"""

from __future__ import annotations

import csv
import io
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


def read_text(path: str, what: str = "file") -> str:
    """The text of ``path`` (UTF-8, a leading byte-order mark dropped), or a one-line
    ValueError naming the file: missing, a directory, unreadable, or not text (a byte that is
    not UTF-8, or a NUL byte: a binary file), with the line of the first bad byte."""
    if os.path.isdir(path):
        raise ValueError(f"{path}: is a directory, not a {what}")
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise ValueError(f"{path}: not a text {what} (line {line}: byte 0x{raw[e.start]:02x} is not UTF-8; "
                         "a binary file?)") from None
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        raise ValueError(f"{path}: not a text {what} (line {line}: a NUL byte; a binary file?)")
    return text


def read_csv(path: str) -> dict:
    """Read a CSV into a dict of numpy columns (float where every cell parses, else str;
    empty cells are NaN in numeric columns). Blank lines are skipped.

    Raises a one-line ValueError naming the file (and the row: row 1 is the first data row,
    blank lines not counted; its line in the file beside it) for a file that is not UTF-8
    text, an empty file, a repeated column name, a row with fewer cells than the header (cut
    off, e.g. an interrupted write) or more (a stray separator)."""
    text = read_text(path, "CSV table")
    try:
        reader = csv.reader(io.StringIO(text, newline=""), strict=True)
        rows = []
        for r in reader:
            rows.append((reader.line_num, r))
    except csv.Error as e:
        raise ValueError(f"{path}: line {reader.line_num}: not a valid CSV row ({e})") from None
    rows = [(n, r) for n, r in rows if any(c.strip() for c in r)]
    if not rows:
        raise ValueError(f"{path}: empty file")
    keys = [k.strip() for k in rows[0][1]]
    seen = set()
    for k in keys:
        if k and k in seen:
            raise ValueError(f"{path}: column {k!r} appears twice in the header")
        seen.add(k)
    body = rows[1:]
    ends = text.endswith(("\n", "\r"))
    for i, (line, r) in enumerate(body):
        if len(r) != len(keys):
            last = i == len(body) - 1
            why = ("cut off: the file ends mid-row, an interrupted write?" if last and not ends and len(r) < len(keys)
                   else "cut off?" if len(r) < len(keys) else "a stray separator or a missing header name?")
            raise ValueError(f"{path}: row {i + 1} (line {line}): {len(r)} cell(s), the header has {len(keys)} "
                             f"({why})")
    out = {}
    for i, k in enumerate(keys):
        cells = [r[i].strip() for _, r in body]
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

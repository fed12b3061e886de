"""Issue 29, the tables' classes: every damaged input table is refused before the work.

Class 5 (damaged tables: runs.csv, local.csv, angles.csv, timeseries.csv with its result.json,
calibration.json), class 1 (a calibration.json or start value out of its physical range),
class 8 (valid calls that crashed: ``calibrate --loss transient`` on a series the model leaves at
rest; debias rows no fit can reach, a start the model is not finite at) and class 4 (calibrate /
debias with an --out that cannot be written). Each CLI case runs ``granular_jax.cli.main(argv)``
in-process: exit status 2, exactly one stderr line naming the file (and the row where there is
one), nothing under --out; API cases ``pytest.raises(ValueError, match=...)`` on the readers.
Every refusal happens before any solve, so the module runs in seconds (the transient case
compiles one small solve).
"""

from __future__ import annotations

import json
import os
import re
import shutil

import numpy as np
import pytest

from granular_jax.cli import main

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")






def _copy(src, dst):
    shutil.copy(os.path.join(DATA, src), dst)
    return dst


def damaged(tmp_path, src, how, column=None):
    """A copy of tests/data/``src`` damaged ``how`` (in the second data row where a row is
    damaged, except ``trunc``: the last row cut off mid-line); returns (path, data row or None)."""
    path = tmp_path / f"{how}_{src}"
    lines = open(os.path.join(DATA, src)).read().rstrip("\n").split("\n")
    header = lines[0].split(",")
    row = 2
    if how == "trunc":
        lines[-1] = lines[-1][: len(lines[-1]) // 2]
        path.write_text("\n".join(lines))  # no line end: the write was interrupted
        return path, len(lines) - 1
    if how == "bin":
        path.write_bytes(bytes(range(256)) * 8)
        return path, None
    if how == "nul":
        path.write_bytes(b"\x00" * 64)
        return path, None
    if how == "empty":
        path.write_text("")
        return path, None
    if how == "nocol":
        j = header.index(column)
        path.write_text("\n".join(",".join(c for k, c in enumerate(ln.split(",")) if k != j) for ln in lines) + "\n")
        return path, None
    if how == "extra":
        lines[row] += ",9"
    elif how == "short":
        lines[row] = ",".join(lines[row].split(",")[:-1])
    else:  # a cell replaced
        j = header.index(column)
        cells = lines[row].split(",")
        cells[j] = {"nonnum": "abc", "nan": "nan", "neg": "-1", "blank": ""}[how]
        lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    return path, row


# ------------------------------------------------------------------------------ 5. damaged tables

TABLES = {  # kind: (table, the column damaged by nonnum / nan / neg / blank / nocol)
    "calibrate-runs": ("runs.csv", "u_top_m_s"),
    "calibrate-local": ("local.csv", "I"),
    "debias": ("angles.csv", "rate_deg_s"),
    "compare": ("angles.csv", "theta_deg"),
}
HOW = ["trunc", "bin", "nul", "empty", "nocol", "extra", "short", "nonnum", "nan", "neg"]


def _table_cmd(kind, path, tmp_path):
    runs = _copy("runs.csv", tmp_path / "good_runs.csv")
    return {
        "calibrate-runs": ["calibrate", "--runs", path, "--loss", "steady"],
        "calibrate-local": ["calibrate", "--runs", runs, "--local", path, "--loss", "local"],
        "debias": ["debias", "--no-figure", "--n-cells", "16", "--data", path],
        "compare": ["compare", "--quiet", "--dem-angles", path],
    }[kind]


@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("kind", sorted(TABLES))
def test_damaged_table_named_with_row_and_column(kind, how, tmp_path, cli):
    table, column = TABLES[kind]
    if kind == "compare" and how == "neg":
        column = "h_over_d"  # a negative angle is an angle; a negative thickness is not
    path, row = damaged(tmp_path, table, how, column)
    out = tmp_path / "out"
    code, err = cli(_table_cmd(kind, path, tmp_path) + ["--out", out])
    names = [path.name]
    if row is not None:
        names.append(f"row {row}")
    if how in ("nonnum", "nan", "neg", "nocol"):
        names.append(column)
    cli.assert_clean(code, err, names, out, every=True)


def test_every_cell_count_and_binary_case_says_what(tmp_path):
    from granular_jax.io import read_csv

    for how, words in (("trunc", "cut off"), ("extra", "the header has"), ("short", "the header has"),
                       ("bin", "not UTF-8"), ("nul", "NUL")):
        path, _ = damaged(tmp_path, "runs.csv", how, "u_top_m_s")
        with pytest.raises(ValueError, match=re.escape(words)):
            read_csv(str(path))
    dup = tmp_path / "dup.csv"
    dup.write_text("a,b,a\n1,2,3\n")
    with pytest.raises(ValueError, match="'a' appears twice"):
        read_csv(str(dup))
    with pytest.raises(ValueError, match="is a directory"):
        read_csv(str(tmp_path))


READERS = [  # (reader, table, damage, column, the words)
    ("read_runs", "runs.csv", "trunc", None, "row 22"),
    ("read_runs", "runs.csv", "extra", None, "row 2"),
    ("read_runs", "runs.csv", "nonnum", "u_top_m_s", "row 2: u_top_m_s"),
    ("read_runs", "runs.csv", "nan", "u_top_m_s", "row 2: u_top_m_s"),
    ("read_runs", "runs.csv", "neg", "u_top_m_s", "row 2: u_top_m_s"),
    ("read_runs", "runs.csv", "neg", "u_top_std_m_s", "row 2: u_top_std_m_s"),
    ("read_runs", "runs.csv", "blank", "steady", "row 2: steady"),
    ("read_runs", "runs.csv", "bin", None, "not a text"),
    ("read_local", "local.csv", "nan", "mu", "row 2: mu"),
    ("read_local", "local.csv", "neg", "I", "row 2: I"),
    ("read_local", "local.csv", "trunc", None, "row 63"),
    ("read_angles", "angles.csv", "trunc", None, "row 12"),
    ("read_angles", "angles.csv", "extra", None, "row 2"),
    ("read_angles", "angles.csv", "bin", None, "not a text"),
    ("read_angles", "angles.csv", "neg", "rate_deg_s", "row 2: rate_deg_s"),
]


@pytest.mark.parametrize("reader,table,how,column,words", READERS)
def test_damaged_tables_refused_by_the_api(reader, table, how, column, words, tmp_path):
    from granular_jax import tables

    path, _ = damaged(tmp_path, table, how, column)
    with pytest.raises(ValueError, match=re.escape(path.name)) as e:
        getattr(tables, reader)(str(path))
    assert words in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_valid_tables_read_as_before():
    """The shipped tables still read (their rows all used as before)."""
    from granular_jax import tables

    runs = tables.read_runs(os.path.join(DATA, "runs.csv"))
    assert runs["flowing"].sum() == 21 and len(runs["flowing"]) == 22
    assert tables.read_local(os.path.join(DATA, "local.csv"))["valid"].all()
    assert len(tables.read_angles(os.path.join(DATA, "angles.csv"))["theta_deg"]) == 12
    for f in ("runs.csv", "local.csv", "angles.csv"):
        getattr(tables, {"runs.csv": "read_runs", "local.csv": "read_local", "angles.csv": "read_angles"}[f])(
            os.path.join(DATA, "flowcurve_small", f))


def _run_dir(tmp_path, how="ok", result=None):
    """A DEM run directory: a 20 ms start ramp from 8 deg at rest (u_top the grains' rattle,
    1e-5 m/s) as timeseries.csv, and its result.json."""
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    t = np.arange(1, 71) * 2.848e-4
    u = 1.5e-5 * (-1.0) ** np.arange(70)
    rows = ["t_s,theta_deg,u_top_m_s"] + [f"{a:.9g},{8 + 10 * a:.9g},{b:.6g}" for a, b in zip(t, u)]
    ts = run / "timeseries.csv"
    if how == "bin":
        ts.write_bytes(bytes(range(256)) * 8)
    else:
        if how == "trunc":
            rows[-1] = rows[-1][:5]
        elif how == "nonnum":
            rows[3] = "0.002,abc,0.002"
        elif how == "extra":
            rows[3] += ",1"
        ts.write_text("\n".join(rows) + ("" if how == "trunc" else "\n"))
    res = result or dict(parameters=dict(protocol="start", rate_deg_s=10.0, threshold_m_s=0.1, angle_deg=8.0),
                         packing_meta=dict(h=6.0, material=dict(rho=2500.0, d=0.00075, phi=0.52, g=9.81)))
    (run / "result.json").write_text(res if isinstance(res, str) else json.dumps(res))
    return ts


@pytest.mark.parametrize("how,words", [("trunc", "row 70"), ("bin", "not a text"), ("nonnum", "row 3: theta_deg"),
                                       ("extra", "row 3")])
def test_damaged_timeseries_named(how, words, tmp_path, cli):
    ts = _run_dir(tmp_path, how)
    out = tmp_path / "out"
    code, err = cli(["calibrate", "--runs", _copy("runs.csv", tmp_path / "r.csv"), "--timeseries", ts,
                         "--loss", "transient", "--out", out])
    cli.assert_clean(code, err, ["timeseries.csv", words], out, every=True)


@pytest.mark.parametrize("result,words", [
    ("\x00\x81binary", "not a text"),
    ('{"parameters": {"protocol": "start", "rate_deg_s": "fast"}}', "must be a number"),
    ('{"parameters": {"protocol": "start", "rate_deg_s": 10}, "packing_meta": {"h": -6}}', "packing_meta.h"),
    ('{"parameters": {"protocol": "start", "rate_deg_s": 10}, "packing_meta": {"h": 6, "material": {"d": 0}}}',
     "material.d"),
    ('{"parameters": {"protocol": "start", "rate_deg_s": 1', "not valid JSON"),
])
def test_damaged_result_json_named(result, words, tmp_path, cli):
    ts = _run_dir(tmp_path, result=result)
    out = tmp_path / "out"
    code, err = cli(["calibrate", "--runs", _copy("runs.csv", tmp_path / "r.csv"), "--timeseries", ts,
                         "--loss", "transient", "--out", out])
    cli.assert_clean(code, err, ["result.json", words], out)


CALIBRATIONS = {  # class 5 (damaged) and class 1 (out of range): (content, the words)
    "bin": (None, "not a text"),
    "trunc": ('{"mu_s": 0.3, "be', "not valid JSON"),
    "nobeta": (json.dumps(dict(mu_s=0.3)), "'beta' is missing"),
    "str": (json.dumps(dict(mu_s="abc", beta=0.7)), "mu_s"),
    "list": (json.dumps([1, 2]), "not a JSON object"),
    "nan": ('{"mu_s": NaN, "beta": 0.9}', "mu_s"),
    "inf": ('{"mu_s": 0.3, "beta": Infinity}', "beta"),
    "huge": (json.dumps(dict(mu_s=0.3, beta=1e300)), "beta must be <="),
    "beta1e3": (json.dumps(dict(mu_s=0.3, beta=1e3)), "beta must be <="),
    "mu5": (json.dumps(dict(mu_s=5.0, beta=0.9)), "mu_s must be <="),
    "phi": (json.dumps(dict(mu_s=0.3, beta=0.9, phi=0.999)), "phi"),
    "phistr": (json.dumps(dict(mu_s=0.3, beta=0.9, phi="x")), "phi"),
    "A": (json.dumps(dict(mu_s=0.3, beta=0.9, A=1e6)), "A must be"),
}


@pytest.mark.parametrize("how", sorted(CALIBRATIONS))
def test_damaged_or_out_of_range_calibration_json_named(how, tmp_path, cli):
    cal = tmp_path / f"cal_{how}.json"
    text, words = CALIBRATIONS[how]
    if text is None:
        cal.write_bytes(bytes(range(256)) * 8)
    else:
        cal.write_text(text)
    out = tmp_path / "out"
    code, err = cli(["compare", "--quiet", "--dem-angles", _copy("angles.csv", tmp_path / "a.csv"),
                         "--calibration", cal, "--out", out])
    cli.assert_clean(code, err, [cal.name, words], out)
    from granular_jax.tables import read_calibration

    with pytest.raises(ValueError, match=re.escape(cal.name)):
        read_calibration(str(cal))


# ------------------------------------------------------------------------------ 1. start values out of range


@pytest.mark.parametrize("command", ["calibrate", "debias"])
@pytest.mark.parametrize("flag,value,name", [("--beta0", "1e300", "beta"), ("--mu-s0", "-1", "mu_s"),
                                             ("--mu-s0", "nan", "mu_s")])
def test_start_values_out_of_range_refused(command, flag, value, name, tmp_path, cli):
    out = tmp_path / "out"
    argv = (["calibrate", "--runs", _copy("runs.csv", tmp_path / "r.csv"), "--loss", "steady"] if command == "calibrate"
            else ["debias", "--no-figure", "--n-cells", "16", "--data", _copy("angles.csv", tmp_path / "a.csv")])
    code, err = cli(argv + [flag, value, "--out", out])
    cli.assert_clean(code, err, [name, flag], out)


def test_start_values_out_of_range_refused_by_the_api():
    from granular_jax.calibrate import calibrate
    from granular_jax.debias import debias

    with pytest.raises(ValueError, match="beta must be <="):
        debias(os.path.join(DATA, "angles.csv"), x0=dict(beta=1e300))
    with pytest.raises(ValueError, match="unknown parameter 'gamma'"):
        calibrate(steady=dict(angle_deg=[20.0, 22.0], h_m=[0.01, 0.01], u_top_m_s=[0.1, 0.2], d_m=7.5e-4, phi=0.52),
                  x0=dict(gamma=1.0))


# ------------------------------------------------------------------------------ 8. valid calls that crashed


def test_zero_jacobian_gives_a_fit_not_nan():
    """The cause of the transient crash, in the least-squares core: residuals that do not depend on
    the parameters (J^T J = 0) made the LM solve NaN; now the fit stays at its start and says so."""
    import jax.numpy as jnp

    from granular_jax.fitting import Term, least_squares

    term = Term(lambda p, d: d["r"] + 0.0 * p["beta"], dict(r=jnp.asarray([1.0, -2.0, 0.5])), False, "flat")
    res = least_squares([term], dict(mu_s=0.3, beta=0.9))
    assert res.values == dict(mu_s=0.3, beta=0.9) and res.converged
    assert any("do not depend on mu_s, beta" in w for w in res.warnings), res.warnings


def test_start_value_error_names_rows():
    import jax.numpy as jnp

    from granular_jax.fitting import StartValueError, Term, least_squares

    term = Term(lambda p, d: jnp.log(d["x"]) * p["mu_s"] - d["y"] * p["beta"],
                dict(x=jnp.asarray([1.0, -1.0, 2.0, -3.0]), y=jnp.ones(4)), False, "steady")
    with pytest.raises(StartValueError, match=r"steady rows 2, 4") as e:
        least_squares([term], dict(mu_s=0.3, beta=0.9))
    assert e.value.rows == {"steady": [1, 3]}


def test_transient_series_at_rest_gives_a_fit(tmp_path, capsys):
    """calibrate --loss transient on a well-formed 20 ms start ramp the model leaves at rest (the
    issue's crash: "beta must be finite (a traced value)"): exit 0, calibration.json, a warning."""
    ts = _run_dir(tmp_path)
    out = tmp_path / "out"
    code = main(["calibrate", "--runs", str(_copy("runs.csv", tmp_path / "r.csv")), "--timeseries", str(ts), "--loss",
                 "transient", "--n-cells", "8", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "Traceback" not in captured.err
    cal = json.loads((out / "calibration.json").read_text())
    assert np.isfinite(cal["mu_s"]) and np.isfinite(cal["beta"])
    assert any("do not depend on" in w for w in cal["warnings"]), cal["warnings"]


UNFIT = "h_over_d,d_m,rate_deg_s,protocol,theta_deg,u_t_m_s\n10,0.00075,1,start,20.1,0.1\n40,0.00075,1,start,17.8,0.1\n"


@pytest.mark.parametrize("rows,words", [
    ("10,0.00075,1,stop,89.0,\n40,0.00075,1,stop,1.0,\n", ["row 3", "theta0_deg 24", "above"]),
    ("10,0.00075,1,start,5.0,0.1\n40,0.00075,1,stop,1.0,\n", ["row 3", "theta0_deg 8", "below"]),
])
def test_debias_names_rows_no_ramp_reaches(rows, words, tmp_path, cli):
    data = tmp_path / "angles.csv"
    data.write_text(UNFIT + rows)
    out = tmp_path / "out"
    code, err = cli(["debias", "--no-figure", "--n-cells", "16", "--data", data, "--out", out])
    cli.assert_clean(code, err, ["angles.csv"] + words, out)


def test_debias_start_the_model_cannot_take_names_rows_and_flags(tmp_path, monkeypatch, cli):
    """A fit whose model is not finite at its start: the file's rows and the start-value flags."""
    import granular_jax.debias as db
    from granular_jax.fitting import StartValueError

    def fail(terms, start, fit, fixed, **kw):
        raise StartValueError({k: start[k] for k in fit}, {"angles": [2, 5]})

    monkeypatch.setattr(db, "least_squares", fail)
    out = tmp_path / "out"
    data = _copy("angles.csv", tmp_path / "a.csv")
    code, err = cli(["debias", "--no-figure", "--n-cells", "16", "--data", data, "--mu-s0", "0.4", "--out", out])
    cli.assert_clean(code, err, ["a.csv", "row(s) 3, 6", "mu_s = 0.4", "--mu-s0", "--beta0"], out)


# ------------------------------------------------------------------------------ 4. unwritable --out


@pytest.fixture
def unwritable(tmp_path):
    """A directory nobody may create, root included: under sysfs (os.access says writable);
    else a chmod-555 directory for a user who is not root."""
    if os.path.isdir("/sys/kernel") and os.access("/sys/kernel", os.W_OK):
        yield "/sys/kernel/granular_jax_test_out"
        return
    if os.geteuid() == 0:
        pytest.skip("no directory root cannot write into")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    yield str(ro / "x")
    ro.chmod(0o755)


@pytest.mark.parametrize("command", ["calibrate", "debias"])
def test_unwritable_out_found_before_the_work(command, unwritable, tmp_path, cli):
    argv = (["calibrate", "--runs", _copy("runs.csv", tmp_path / "r.csv"), "--loss", "steady"] if command == "calibrate"
            else ["debias", "--no-figure", "--n-cells", "16", "--data", _copy("angles.csv", tmp_path / "a.csv")])
    code, err = cli(argv + ["--out", unwritable])
    cli.assert_clean(code, err, ["out", os.path.dirname(unwritable)])
    assert not os.path.exists(unwritable)


@pytest.mark.parametrize("steady,local,words", [
    (dict(angle_deg=[95.0, 22.0]), None, "steady: angle_deg[0] must be in (-90, 90)"),
    (dict(h_m=[0.01]), None, "column 'h_m' has 1 values"),
    (dict(u_top_m_s=[0.1, -0.5]), None, "u_top_m_s[1] must be finite and > 0"),
    (dict(u_top_m_s=[0.1, np.nan]), None, "u_top_m_s[1]"),
    (dict(phi=1.5), None, "phi[0] must be in (0, 1)"),
    (None, dict(I=[0.1, -0.2], mu=[0.3, 0.4]), "local: I[1] must be finite and >= 0"),
    (None, dict(I=[0.1, 0.2], mu=[0.3, np.nan]), "local: mu[1] must be finite"),
])
def test_calibrate_api_checks_its_data_like_the_tables(steady, local, words):
    """The API's dicts get the tables' checks (before: numpy's 'Singular matrix', jax's broadcasting
    message, or a negative u_top fitted)."""
    from granular_jax.calibrate import calibrate

    base = dict(angle_deg=[20.0, 22.0], h_m=[0.015, 0.015], u_top_m_s=[0.1, 0.2], d_m=7.5e-4, phi=0.52)
    with pytest.raises(ValueError, match=re.escape(words)):
        calibrate(steady=None if steady is None else dict(base, **steady), local=local)


def test_transient_series_with_a_nan_point_named():
    from granular_jax.calibrate import transient_term

    s = dict(t_s=[0.1, 0.2, 0.3], u_top_m_s=[0.0, np.nan, 0.1], h_m=0.01, protocol="start", rate_deg_s=10.0)
    with pytest.raises(ValueError, match="transient series 0: point 1 is not finite"):
        transient_term([s])

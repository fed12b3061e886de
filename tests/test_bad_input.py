"""Issue 29, the continuum commands and the API (sweep, history, quasi-static, erosion; params,
rheology, sweep): every bad input is refused before any work.

One parametrised test per class of the issue owned here (1 magnitudes, 2 sizes, 3 rules stated in
--help, 4 unwritable --out, 9 hints). Each CLI case runs ``granular_jax.cli.main(argv)`` in-process
and asserts exit status 2, exactly one line on stderr naming the parameter (or file), and nothing
under ``--out`` afterwards. Every case fails in the flag checks, before any solve (the module runs
in seconds). API cases: ``pytest.raises(ValueError, match=...)`` and traced values under jax.jit.
"""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from granular_jax.cli import main

jax.config.update("jax_enable_x64", True)






SW = ["sweep", "--quiet", "--protocol", "start", "--h", "10", "--rate", "1", "--ut", "0.1"]
SWS = ["sweep", "--quiet", "--protocol", "stop", "--h", "10", "--rate", "1"]
QS = ["quasi-static", "--h", "10", "--ut", "0.1", "--rate", "1"]
HI = ["history", "--h", "10", "--rate", "1"]
ER = ["erosion", "--quiet", "--h-start", "10", "--rate", "1", "--ut", "0.1"]

# ------------------------------------------------------------------------------ 1. magnitudes

MAGNITUDES = [  # (argv, the name in the message); the probe's cases and their siblings
    (QS + ["--beta", "1e3"], "beta"), (QS + ["--beta", "1e300"], "beta"), (QS + ["--beta", "1e-300"], "beta"),
    (QS + ["--phi", "1e-9"], "phi"),
    (QS + ["--phi", "0.95"], "phi"), (QS + ["--d", "1e-12"], "d must"), (QS + ["--d", "1e3"], "d must"),
    (QS + ["--rho", "1e300"], "rho"), (QS + ["--rho", "1e-300"], "rho"), (QS + ["--h", "1e-9"], "h must"),
    (QS + ["--h", "1e9"], "h must"), (QS + ["--ut", "1e9"], "u_t"), (QS + ["--mu-s", "5"], "mu_s"),
    (QS + ["--mu-s", "1e3"], "mu_s"), (QS + ["--rate", "1e9"], "rate"),
    (SW + ["--beta", "1e300"], "beta"), (SW + ["--beta", "1e3"], "beta"), (SW + ["--h", "1e-6"], "h must"),
    (SW + ["--h", "1e6"], "h must"), (SW + ["--ut", "1e3"], "u_t"), (SW + ["--mu-s", "5"], "mu_s"),
    (SW + ["--rate", "1e6"], "rate"), (SW + ["--d", "1"], "d must"),
    (SWS + ["--u-stop", "10"], "u_stop"),  # above the initial flow: "detected" at theta0
    (SWS + ["--mu-s", "0.5"], "stop_theta0"),  # arctan 0.5 = 26.6 deg: the 24 deg stop ramp starts at rest
    (SWS + ["--rheology", "nonlocal", "--A", "1e6"], "A must"),
    (SWS + ["--rheology", "nonlocal", "--t0", "10"], "t0"),
    (SWS + ["--rheology", "nonlocal", "--g-min", "1e6"], "g_min"),
    (["history", "--rate", "1", "--h", "1e6"], "h must"), (HI + ["--beta", "1e3"], "beta"),
    (HI + ["--rate", "1e4"], "rate"),
    (ER + ["--beta", "1e300"], "beta"), (ER + ["--h-start", "1e6"], "h_start"), (ER + ["--length", "1e6"], "length"),
    (ER + ["--mu-s", "5"], "mu_s"), (ER + ["--ut", "1e3"], "u_t"), (ER + ["--n-cells", "3"], "n_cells"),
]


@pytest.mark.parametrize("argv,name", MAGNITUDES, ids=[" ".join(a[0][-2:]) + f" [{a[0][0]}]" for a in MAGNITUDES])
def test_magnitudes_refused_with_their_range(argv, name, tmp_path, cli):
    out = tmp_path / "out"
    has_out = argv[0] != "quasi-static"
    code, err = cli(argv + (["--out", out] if has_out else []))
    cli.assert_clean(code, err, name, out if has_out else None)
    if "must be <=" in err[0] or "must be >=" in err[0]:
        assert "(" in err[0], err[0]  # the reason of the range


def _api_cases():
    import granular_jax as gj
    from granular_jax.params import Material, Rheology
    from granular_jax.rheology import Nonlocal, critical_thickness, h_stop, theta_start_qs
    from granular_jax.sweep import sweep

    def sw(**kw):
        return lambda: sweep(h_over_d=[10], rate_deg_s=[1.0], u_t=[0.1], protocols=("start",), progress=False, **kw)

    return [
        (lambda: Rheology(beta=1e3).validate(), "beta must be <= 10"),
        (lambda: Rheology(mu_s=5.0).validate(), "mu_s must be <= 2"),
        (lambda: Rheology(mu_s=-0.1).validate(), r"^mu_s must be > 0, got -0.1$"),
        (lambda: Material(phi=1e-9).validate(), r"phi must be in \(0.3, 0.91\)"),
        (lambda: Material(d=1e-12).validate(), "d must be >= 1e-06 m"),
        (lambda: Material(rho=1e300).validate(), "rho must be <= 30000"),
        (lambda: Material(g=1e9).validate(), "g must be <= 10000"),
        (lambda: Nonlocal(A=1e6).validate(), "A must be <= 10"),
        (lambda: Nonlocal(t0=10.0).validate(), "t0 must be <= 1 s"),
        (lambda: Nonlocal(g_min=1e6).validate(), "g_min must be <= 0.01"),
        (lambda: theta_start_qs(0.0075, 0.1, Rheology(beta=1e3)), "beta"),
        (lambda: theta_start_qs(0.0075, 0.1, Rheology(), Material(phi=1e-9)), "phi"),
        (lambda: gj.continuum.threshold_angle(0.0075, gj.Protocol.make("start", 1.0), gj.Rheology(beta=1e300)),
         "beta"),
        (lambda: critical_thickness(1.0, Rheology(mu_s=5.0)), "mu_s"),
        (lambda: h_stop(20.0, Nonlocal(A=20.0)), "A must"),
        (sw(beta=[1e300]), "beta"),
        (sw(mu_s=[5.0]), "mu_s"),
        (lambda: sweep([10], [1.0], protocols=("stop",), u_stop=10.0, progress=False), "u_stop must be <"),
    ]


@pytest.mark.parametrize("i", range(18))
def test_magnitudes_refused_by_the_api(i):
    fn, match = _api_cases()[i]
    with pytest.raises(ValueError, match=match):
        fn()


def test_no_root_below_the_give_up_angle_is_not_detected():
    """eq 7 where u_t is not reached below 80 deg: NaN (not detected), eagerly and under jit; the
    angles that have a root are unchanged (the paper's 19.156 deg at 10 d, u_t = 0.1 m/s)."""
    from granular_jax.params import Rheology
    from granular_jax.rheology import theta_start_qs

    h = np.array([10.0, 1.0]) * 0.75e-3  # u(1 d; 80 deg) = 0.098 m/s < 0.1
    eager = np.rad2deg(np.asarray(theta_start_qs(h, 0.1)))
    assert eager[0] == pytest.approx(19.156199, abs=1e-5) and np.isnan(eager[1])
    jitted = np.rad2deg(np.asarray(jax.jit(lambda h_, b: theta_start_qs(h_, 0.1, Rheology(beta=b)))(h, 0.93)))
    np.testing.assert_allclose(jitted[0], eager[0], rtol=1e-12)
    assert np.isnan(jitted[1])
    assert np.isnan(float(theta_start_qs(0.0075, 9.0, Rheology(beta=10.0))))  # the range's corner


@pytest.mark.parametrize("field,value", [("beta", 1e3), ("mu_s", 5.0)])
def test_magnitudes_refused_under_jit(field, value):
    """A traced value out of its range: the run-time error names it (not the root finder)."""
    from granular_jax.params import Rheology
    from granular_jax.rheology import theta_start_qs

    fn = jax.jit(lambda v: theta_start_qs(0.0075, 0.1, Rheology(**{field: v})))
    with pytest.raises(Exception, match=f"{field} must be <= "):
        jax.block_until_ready(fn(value))


def test_nonlocal_ranges_refused_under_jit():
    from granular_jax.rheology import Nonlocal, h_stop

    with pytest.raises(Exception, match="A must be <= 10"):
        jax.block_until_ready(jax.jit(lambda a: h_stop(20.0, Nonlocal(A=a)))(50.0))


def test_paper_values_stay_valid():
    """Table II, the paper's rates 0.1-10 deg/s, h 10-150 d and thresholds are inside the ranges."""
    from granular_jax.params import Material, Rheology
    from granular_jax.rheology import Nonlocal

    Rheology().validate(), Material().validate(), Nonlocal().validate()
    Nonlocal(A=0.0, t0=0.0, g_min=0.0).validate()  # the local limit
    from granular_jax.cli.continuum import check_h, check_rate, check_ut

    check_h("h", [10.0, 150.0]), check_rate([0.1, 1.0, 10.0]), check_ut([0.05, 0.1])


# ------------------------------------------------------------------------------ 2. sizes

SIZES = [  # each refused from the flags alone, with the estimate
    (["sweep", "--quiet", "--protocol", "start", "--h", "1:1000:0.01", "--rate", "0.1:100:0.1", "--ut", "0.1"],
     "solves"),
    (["sweep", "--quiet", "--protocol", "start", "--h", "1:1000:0.01", "--rate", "1", "--ut", "0.1", "--n-cells",
      "4096"], "n_cells"),
    (["sweep", "--quiet", "--h", "1:1000:1", "--rate", "0.1:10:0.1", "--ut", "0.01:1:0.01"], "solves"),
    (["quasi-static", "--h", "1:1000:0.01", "--ut", "0.001:10:0.001"], "roots"),
    (["quasi-static", "--h", "1:1000:0.1", "--ut", "0.01:10:0.01"], "roots"),
]


@pytest.mark.parametrize("argv,name", SIZES)
def test_sizes_refused_with_an_estimate(argv, name, tmp_path, cli):
    out = tmp_path / "out"
    has_out = argv[0] != "quasi-static"
    code, err = cli(argv + (["--out", out] if has_out else []))
    cli.assert_clean(code, err, name, out if has_out else None)
    assert "GiB" in err[0], err[0]


# ------------------------------------------------------------------------------ 3. rules in --help

RULES = [
    (SW + ["--A", "0.5"], "--A"),  # NGF flags without --rheology nonlocal
    (SW + ["--t0", "0.01"], "--t0"),
    (SW + ["--g-min", "1e-5"], "--g-min"),
    (HI + ["--A", "0.5"], "--A"),
    (QS + ["--A", "0.5"], "--A"),
    (QS + ["--rheology", "nonlocal", "--t0", "0.01"], "--t0"),  # h_stop does not depend on t0
    (SW + ["--u-stop", "0.01"], "u_stop"),  # a stop threshold for start ramps only
    (SWS + ["--ut", "0.2"], "u_t"),  # a start threshold for stop ramps only
    (SWS + ["--rheology", "nonlocal", "--u-stop", "0"], "u_stop"),
    (ER + ["--window", "0"], "window"),
    (ER + ["--window", "0.001"], "window"),  # narrower than one cell (1 m / 200)
    (ER + ["--u-stop", "0.2"], "u_stop"),
    (ER + ["--camera", "1.5"], "camera"),
    (ER + ["--history", "1e9,1,0.1"], "history"),
]


@pytest.mark.parametrize("argv,name", RULES)
def test_rules_stated_in_help_are_enforced(argv, name, tmp_path, cli):
    out = tmp_path / "out"
    has_out = argv[0] != "quasi-static"
    code, err = cli(argv + (["--out", out] if has_out else []))
    cli.assert_clean(code, err, name, out if has_out else None)


@pytest.mark.parametrize("command", ["sweep", "history", "quasi-static", "erosion"])
def test_help_states_the_ranges(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for flag in ("--beta", "--mu-s", "--rho"):
        assert flag in text
    assert "range [0.001, 10]" in text and "range [1, 1000] grain diameters" in text, text


# ------------------------------------------------------------------------------ 4. unwritable --out


def _unwritable(tmp_path, how):
    if how == "under-a-file":
        f = tmp_path / "afile"
        f.write_text("x")
        return f / "x", "is a file"
    if how == "deep-under-a-file":
        f = tmp_path / "afile"
        f.write_text("x")
        return f / "x" / "y", "is a file"
    if how == "the-file":
        f = tmp_path / "afile"
        f.write_text("x")
        return f, "is a file"
    if how == "sysfs":  # mkdir refused with EPERM, root included; os.access says writable
        return "/sys/kernel/granular_jax_out_probe", "cannot write in the directory '/sys/kernel'"
    raise AssertionError(how)


WRITERS = [SW, SWS, HI, ER]


@pytest.mark.parametrize("how", ["under-a-file", "deep-under-a-file", "the-file", "sysfs"])
@pytest.mark.parametrize("i", range(len(WRITERS)), ids=["sweep", "sweep-stop", "history", "erosion"])
def test_unwritable_out_found_before_the_work(i, how, tmp_path, cli):
    out, says = _unwritable(tmp_path, how)
    code, err = cli(WRITERS[i] + ["--out", out])
    cli.assert_clean(code, err, "out")
    assert says in err[0], err[0]
    assert not os.path.exists("/sys/kernel/granular_jax_out_probe")
    assert sorted(os.listdir(tmp_path)) in ([], ["afile"])


def test_check_out_leaves_nothing(tmp_path):
    from granular_jax.cli.common import check_out, check_out_file

    check_out(str(tmp_path / "new"))
    check_out(str(tmp_path))
    check_out_file(str(tmp_path / "p.npz"))
    assert os.listdir(tmp_path) == []
    with pytest.raises(ValueError, match="cannot"):
        check_out_file("/sys/kernel/granular_jax_probe.npz")
    with pytest.raises(ValueError, match="is a directory"):
        check_out_file(str(tmp_path))


# ------------------------------------------------------------------------------ 9. hints


def _raise(error):
    def fn(args):
        raise error
    return fn


HINTS = [  # (error raised by a command, a fragment the one line must hold, one it must not)
    (ModuleNotFoundError("lmp not found: LAMMPS runs need the optional extra, pip install 'granular-jax[lammps]' "
                         "(the lammps and mpich wheels)", name="lammps"), "granular-jax[lammps]", "pip install lammps"),
    (ModuleNotFoundError("No module named 'mpich'", name="mpich"), "granular-jax[lammps]", "pip install mpich"),
    (ModuleNotFoundError("No module named 'lammps'", name="lammps"), "granular-jax[lammps]", "pip install lammps"),
    (MemoryError("Unable to allocate 2.85 GiB for an array with shape (382050100,)"), "out of memory", "Traceback"),
    (RuntimeError("continuum history did not finish: max_steps reached"), "did not finish", "Traceback"),
]


@pytest.mark.parametrize("error,says,never", HINTS, ids=["lmp", "mpich", "lammps", "memory", "solver"])
def test_hints_point_the_right_way(error, says, never, monkeypatch, cli):
    import granular_jax.cli.continuum as cc

    monkeypatch.setattr(cc, "cmd_quasi_static", _raise(error))
    code, err = cli(["quasi-static"])
    assert code == 2 and len(err) == 1, err
    assert says in err[0] and never not in err[0], err[0]


def test_history_solver_failure_names_h(monkeypatch, tmp_path, cli):
    """A solver that gives up on a valid-looking history: one line naming h, exit 2, nothing written."""
    import granular_jax.continuum.ramps as ramps

    def give_up(*a, **k):
        raise RuntimeError("continuum history did not finish: diffrax RESULTS max_steps_reached")

    monkeypatch.setattr(ramps, "flow_development", give_up)
    out = tmp_path / "out"
    code, err = cli(HI + ["--out", out])
    cli.assert_clean(code, err, "h = 10 d", out)


def test_traced_error_becomes_one_line(monkeypatch, cli):
    """An equinox run-time check escaping a solve: its own message, without the callback traceback."""
    import granular_jax.cli.continuum as cc

    text = ("INTERNAL: CpuCallback error\nTraceback (most recent call last):\n  File \"x\", line 1\n"
            "equinox._errors._EquinoxRuntimeError: beta must be finite (a traced value, inside jit/vmap/grad)\n"
            "\n--------------------\nAn error occurred during the runtime of your JAX program!")
    monkeypatch.setattr(cc, "cmd_quasi_static", _raise(RuntimeError(text)))
    code, err = cli(["quasi-static"])
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("granular-jax: error: beta must be finite"), err[0]


def test_missing_lmp_from_the_lammps_module(monkeypatch):
    """The real dem/lammps executable() message reaches the user unchanged (the extra, not pip install lammps)."""
    import shutil

    import granular_jax.dem.lammps.runner as runner

    monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    with pytest.raises(ModuleNotFoundError) as info:
        runner.executable()
    from granular_jax.cli import missing_dependency_hint

    line = missing_dependency_hint(info.value)
    assert "granular-jax[lammps]" in line and "pip install lammps" not in line, line


@pytest.mark.parametrize("flags,name", [(["--beta", "1e3"], "beta"), (["--mu-s", "5"], "mu_s"),
                                        (["--calibration", "@huge"], "cal.json"), (["--phi", "0.1"], "phi")])
def test_compare_magnitudes_refused(flags, name, tmp_path, cli):
    """compare (its command is in cli/continuum.py): flags and a calibration.json out of range."""
    import json
    import shutil

    angles = tmp_path / "angles.csv"
    shutil.copy(os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "angles.csv"), angles)
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps(dict(mu_s=0.3, beta=1e300)))
    flags = [str(cal) if f == "@huge" else f for f in flags]
    out = tmp_path / "out"
    code, err = cli(["compare", "--quiet", "--dem-angles", angles, *flags, "--out", out])
    cli.assert_clean(code, err, name, out)

"""Issue 29, the DEM commands: every input checked before the work, and a resumed run is the
run it resumes. One parametrised test per class (2 sizes, 3 rules of --help, 4 unwritable
--out, 6 packings, 7 resume, 8 the dtype cache, 9 the LAMMPS hint): each CLI case runs
``granular_jax.cli.main(argv)`` in-process and must exit 2 with one stderr line naming the
parameter or file, --out left empty. Every case fails before any heavy work: the only
computations are the session's small packing (conftest), one blown-up run that leaves a
checkpoint (class 7) and two table allocations (class 8)."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from granular_jax.cli import main






def edit_packing(src, dst, **edits):
    """A copy of the packing ``src``: arrays replaced (a value or a function of the old one),
    ``meta`` keys updated."""
    with np.load(src) as z:
        a = {k: z[k] for k in z.files}
    meta = json.loads(str(a["meta"]))
    for k, v in edits.items():
        if k == "meta":
            meta.update(v(meta) if callable(v) else v)
        else:
            a[k] = v(a[k]) if callable(v) else v
    a["meta"] = np.array(json.dumps(meta))
    np.savez(dst, **a)
    return str(dst)


def _set(a, where, value):
    a = np.array(a, dtype=float)
    a[where] = value
    return a


def _open_meta(meta):
    """The meta of an open chute (what the kind checks read; the file is never run)."""
    return dict(open_end=dict(length=20.0, lx=28.0, n_base=meta["n_base"], n_wall=0, n_gate=0, park_z0=20.0,
                              camera=10.0, window=4.0), open=True, fill_deg=14.3)


@pytest.fixture(scope="module")
def packing(small_packing):
    return small_packing[0]


@pytest.fixture(scope="module")
def open_packing(packing, tmp_path_factory):
    return edit_packing(packing, tmp_path_factory.mktemp("open") / "open.npz", meta=_open_meta)


RUN = ["dem", "run", "--quiet", "--duration", "0.02"]
PREP = ["dem", "prepare", "--h", "6", "--lx", "8", "--pour-s", "0.2", "--flow-s", "0.5", "--steady-window", "0",
        "--settle-s", "0.2"]
EXPORT = ["dem", "lammps", "export"]

# ------------------------------------------------------------------------------ 2. sizes

SIZES = [  # (argv, out name, names any of which the line must hold)
    (["dem", "prepare", "--h", "1e7", "--lx", "10"], "p.npz", "grains"),
    (["dem", "prepare", "--h", "6", "--lx", "1e7"], "p.npz", "grains"),
    (["dem", "prepare", "--open", "--h", "1e6", "--lx", "1e3"], "p.npz", "grains"),
    (["dem", "flow-curve", "--quiet", "--h", "6", "--lx", "8", "--angle", "22", "--packings", "1000000"], "o",
     "packings"),
    (["dem", "flow-curve", "--quiet", "--h", "1e4", "--lx", "1e4", "--angle", "22", "--packings", "1"], "o",
     "grains"),
    (["dem", "angles", "--quiet", "--h", "6", "--lx", "8", "--packings", "100000", "--rates", "1,2,5,10"], "o",
     "packings x rates"),
    (EXPORT + ["--snapshots", "1000000000", "@packing"], "o", "snapshots"),
    (EXPORT + ["--protocol", "start", "--restart-every", "1", "--duration", "1e6", "@packing"], "o",
     "restart-every"),
]


def _argv(argv, packing, open_packing=None):
    return [packing if a == "@packing" else open_packing if a == "@open" else a for a in argv]


@pytest.mark.parametrize("argv,out,names", SIZES, ids=[f"size{i}" for i in range(len(SIZES))])
def test_sizes_refused_with_an_estimate(argv, out, names, packing, tmp_path, cli):
    out = tmp_path / out
    code, err = cli(_argv(argv, packing) + ["--out", out])
    cli.assert_clean(code, err, names, out)
    assert "GB" in err[0] or "steps" in err[0], err[0]


def test_size_estimate_by_the_api():
    from granular_jax.dem.prepare import check_geometry
    with pytest.raises(ValueError, match="grains"):
        check_geometry(1e7, 10)
    check_geometry(20, 40, 2)  # the defaults fit


# ------------------------------------------------------------------------------ 3. rules in --help

RULES = [  # (argv, out name, the name in the line)
    (PREP + ["--float32", "--stiffness-scale", "1"], "p.npz", "stiffness-scale"),
    (RUN + ["--float32", "--stiffness-scale", "1", "@packing"], "o", "stiffness-scale"),
    (RUN + ["--protocol", "erosion", "--float32", "--stiffness-scale", "10", "@open"], "o", "stiffness-scale"),
    (["dem", "flow-curve", "--quiet", "--h", "6", "--lx", "8", "--angle", "22", "--float32", "--stiffness-scale",
      "1"], "o", "stiffness-scale"),
    (EXPORT + ["--restart-every", "-5", "@packing"], "o", "restart-every"),
    (EXPORT + ["--snapshots", "-1", "@packing"], "o", "snapshots"),
    (EXPORT + ["--protocol", "start", "--window", "10", "--duration", "1", "@packing"], "o", "window"),
    (EXPORT + ["--protocol", "erosion", "@packing"], "o", "protocol"),
    (RUN + ["--protocol", "start", "--window", "10", "@packing"], "o", "window"),
    (RUN + ["--protocol", "erosion", "--window", "10", "@open"], "o", "window"),
    (["dem", "run", "--quiet", "--protocol", "stop", "--preflow", "1", "--preflow-min", "5", "--steady-window",
      "0.2", "@packing"], "o", "preflow"),
    (["dem", "run", "--quiet", "--protocol", "stop", "--preflow", "1", "--preflow-min", "5", "--steady-window",
      "0", "@packing"], "o", "preflow-min"),
    (["dem", "flow-curve", "--quiet", "--h", "6", "--lx", "8", "--angle", "22", "--preflow", "1", "--preflow-min",
      "5"], "o", "preflow-min"),
    (RUN + ["--protocol", "erosion", "--u-stop", "0.2", "--ut", "0.1", "@open"], "o", "u-stop"),
    (RUN + ["--protocol", "erosion", "--camera", "1e6", "@open"], "o", "camera"),
    (RUN + ["--protocol", "erosion", "--camera-width", "25", "@open"], "o", "camera-width"),
    (PREP + ["--fill-angle", "95", "--open", "--lx", "20"], "p.npz", "fill-angle"),
    (PREP + ["--fill-angle", "30"], "p.npz", "fill-angle"),
    (["dem", "angles", "--quiet", "--h", "6", "--lx", "8", "--theta0", "30", "--theta-top", "20"], "o", "theta0"),
    (RUN + ["--protocol", "start", "--u-stop", "0.01", "@packing"], "o", "u-stop"),  # erosion only
    (RUN + ["--camera", "5", "@packing"], "o", "camera"),
    (["dem", "flow-curve", "--quiet", "--h", "6", "--lx", "8", "--angle", "22", "--np", "2"], "o", "np"),
    (RUN + ["--snapshot-every", "1e-9", "@packing"], "o", "snapshot-every"),
    (RUN + ["--protocol", "erosion", "--snapshot-every", "1e-9", "@open"], "o", "snapshot-every"),
]


@pytest.mark.parametrize("argv,out,name", RULES, ids=[f"rule{i}" for i in range(len(RULES))])
def test_rules_stated_in_help_are_enforced(argv, out, name, packing, open_packing, tmp_path, cli):
    out = tmp_path / out
    code, err = cli(_argv(argv, packing, open_packing) + ["--out", out])
    cli.assert_clean(code, err, name, out)


def test_rules_by_the_api():
    from granular_jax.dem.settings import Settings
    with pytest.raises(ValueError, match="stiffness-scale"):
        Settings(float32=True, stiffness_scale=1.0).validate()
    with pytest.raises(ValueError, match="theta0"):
        Settings(start_theta0_deg=30.0, theta_top_deg=20.0).validate()
    Settings().validate()
    Settings(float32=True).validate()  # the default stiffness scale (100) is valid in float32


# ------------------------------------------------------------------------------ 4. unwritable --out


@pytest.fixture
def unwritable():
    """A path whose parent exists and refuses new entries for every user (root included: sysfs
    says W_OK and refuses mkdir), so only a check that tries to create finds it."""
    base = "/sys/kernel"
    probe = os.path.join(base, "granular_jax_probe")
    if not os.path.isdir(base):
        pytest.skip("no sysfs")
    try:
        os.mkdir(probe)
    except OSError:
        return probe
    os.rmdir(probe)
    pytest.skip("sysfs is writable here")


WRITERS = [
    PREP,
    ["dem", "run", "--quiet", "--protocol", "start", "--duration", "0.02", "@packing"],
    ["dem", "run", "--quiet", "--protocol", "erosion", "--duration", "0.02", "@open"],
    ["dem", "flow-curve", "--quiet", "--h", "6", "--lx", "8", "--angle", "22", "--packings", "1"],
    ["dem", "angles", "--quiet", "--h", "6", "--lx", "8", "--packings", "1"],
    EXPORT + ["@packing"],
]


@pytest.mark.parametrize("argv", WRITERS, ids=[f"writer{i}" for i in range(len(WRITERS))])
def test_unwritable_out_found_before_the_work(argv, packing, open_packing, unwritable, cli):
    code, err = cli(_argv(argv, packing, open_packing) + ["--out", unwritable])
    cli.assert_clean(code, err, "out")
    assert not os.path.exists(unwritable) and not os.path.exists(unwritable + ".npz")


# ------------------------------------------------------------------------------ 6. packings


def _bad_packings(packing, tmp_path):
    p = lambda name: tmp_path / f"{name}.npz"  # noqa: E731
    text = tmp_path / "text.npz"
    text.write_text("hello")
    return [
        (edit_packing(packing, p("nanvel"), vel=lambda a: _set(a, (-1, 0), np.nan)), "vel"),
        (edit_packing(packing, p("infpos"), pos=lambda a: _set(a, (-1, 1), np.inf)), "pos"),
        (edit_packing(packing, p("nanomega"), omega=lambda a: _set(a, -1, np.nan)), "omega"),
        (edit_packing(packing, p("nanshear"), shear=lambda a: _set(a, (0, 0), np.nan)), "shear"),
        (edit_packing(packing, p("shape"), pos=lambda a: a[:-3]), "pos"),
        (edit_packing(packing, p("velshape"), vel=lambda a: a[:, :1]), "vel"),
        (edit_packing(packing, p("outside"), pos=lambda a: _set(a, (-1, 1), 1e6)), "pos"),
        (edit_packing(packing, p("below"), pos=lambda a: _set(a, (-1, 1), -2.0)), "pos"),
        (edit_packing(packing, p("negdiam"), diameter=lambda a: _set(a, -1, -1.0)), "diameter"),
        (edit_packing(packing, p("zerodiam"), diameter=lambda a: _set(a, 0, 0.0)), "diameter"),
        (edit_packing(packing, p("format"), meta=dict(format="other/9")), "format.npz"),
        (str(text), "text.npz"),
    ]


COMMANDS = {
    "run": ["dem", "run", "--quiet", "--protocol", "start", "--duration", "0.02"],
    "steady": ["dem", "run", "--quiet", "--duration", "0.02"],
    "export": EXPORT,
}


@pytest.mark.parametrize("i", range(12))
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_bad_packing_refused_at_load(i, command, packing, tmp_path, cli):
    path, name = _bad_packings(packing, tmp_path)[i]
    out = tmp_path / "out"
    code, err = cli(COMMANDS[command] + [path, "--out", out])
    cli.assert_clean(code, err, name, out)
    assert os.path.basename(path) in err[0]


@pytest.mark.parametrize("argv,names", [
    (RUN + ["--protocol", "steady", "@open"], ("open", "erosion")),
    (RUN + ["--protocol", "start", "@open"], ("open", "erosion")),
    (RUN + ["--protocol", "stop", "@open"], ("open", "erosion")),
    (RUN + ["--protocol", "erosion", "@packing"], ("periodic", "erosion")),
    (EXPORT + ["@open"], ("open",)),
    (EXPORT + ["--protocol", "start", "@open"], ("open",)),
], ids=["open-steady", "open-start", "open-stop", "periodic-erosion", "open-export", "open-export-start"])
def test_packing_of_the_wrong_kind(argv, names, packing, open_packing, tmp_path, cli):
    out = tmp_path / "out"
    code, err = cli(_argv(argv, packing, open_packing) + ["--out", out])
    cli.assert_clean(code, err, names, out)
    assert "packing" in err[0]


def test_bad_packing_refused_by_the_api(packing, tmp_path):
    from granular_jax.dem.files import load_sim, read_npz
    bad = edit_packing(packing, tmp_path / "nanvel.npz", vel=lambda a: _set(a, (-1, 0), np.nan))
    with pytest.raises(ValueError, match="'vel' of grain"):
        read_npz(bad)
    with pytest.raises(ValueError, match="nanvel.npz"):
        load_sim(bad)


# ------------------------------------------------------------------------------ 7. resume


@pytest.fixture(scope="module")
def checkpointed(packing, tmp_path_factory):
    """OUT holding only the checkpoint.npz of a start run at 10 deg/s, written by the run's own
    harness: the run "blows up" at once (run_protocol replaced), and a blow-up keeps exactly
    the checkpoint of the last good state (as a SIGKILL after the first checkpoint would)."""
    import granular_jax.cli.dem as clidem
    from granular_jax.dem.errors import BlowUpError

    out = tmp_path_factory.mktemp("ck") / "run"
    real = clidem.run_protocol

    def blow(*a, **k):
        raise BlowUpError("test: stopped at once")

    clidem.run_protocol = blow
    try:
        code = main(["dem", "run", "--quiet", "--protocol", "start", "--rate", "10", "--duration", "1.0",
                     packing, "--out", str(out)])
    finally:
        clidem.run_protocol = real
    assert code == 3 and sorted(os.listdir(out)) == ["checkpoint.npz"]
    return str(out)


RESUMES = [  # (flags, the name of the first difference)
    (["--protocol", "start", "--rate", "1"], "--rate"),
    (["--protocol", "stop", "--rate", "10"], "--protocol"),
    (["--protocol", "steady", "--rate", "10"], "--protocol"),
    (["--protocol", "start", "--rate", "10", "--ut", "0.5"], "--ut"),
    (["--protocol", "start", "--rate", "10", "--float32"], "--float32"),
    (["--protocol", "start", "--rate", "10", "--stiffness-scale", "2000"], "--stiffness-scale"),
    (["--protocol", "start", "--rate", "10", "--dt", "0.05"], "--dt"),
    (["--protocol", "start", "--rate", "10", "--angle", "12"], "--angle"),
    (["--protocol", "start", "--rate", "10", "--window", "0.1"], "--window"),
    (["--protocol", "start", "--rate", "10", "--duration", "0.5"], "--duration"),  # shorter: refused
    (["--protocol", "start", "--rate", "10", "--steady-tol", "0.5"], "--steady-tol"),
]


@pytest.mark.parametrize("flags,name", RESUMES, ids=[n + str(i) for i, (f, n) in enumerate(RESUMES)])
def test_resume_with_other_values_names_the_first_difference(flags, name, checkpointed, packing, tmp_path, cli):
    out = tmp_path / "run"
    shutil.copytree(checkpointed, out)
    flags = flags if "--duration" in flags else flags + ["--duration", "1.0"]
    code, err = cli(["dem", "run", "--quiet", *flags, "--resume", packing, "--out", out])
    assert code == 2 and len(err) == 1, (code, err)
    assert name in err[0] and "resume" in err[0] and "checkpoint" in err[0], err
    assert sorted(os.listdir(out)) == ["checkpoint.npz"]


@pytest.mark.parametrize("which", ["other", "open", "periodic-as-erosion"])
def test_resume_from_another_packing_named(which, checkpointed, packing, open_packing, tmp_path, cli):
    out = tmp_path / "run"
    shutil.copytree(checkpointed, out)
    if which == "other":  # the same kind and shapes, one grain moved
        other = edit_packing(packing, tmp_path / "other.npz", vel=lambda a: _set(a, (-1, 0), 0.125))
        argv = ["--protocol", "start", "--rate", "10", other]
    elif which == "open":
        argv = ["--protocol", "erosion", "--rate", "10", open_packing]
    else:  # the AttributeError: a periodic run's checkpoint resumed as erosion
        argv = ["--protocol", "erosion", "--rate", "10", packing]
    code, err = cli(["dem", "run", "--quiet", "--duration", "1.0", *argv, "--resume", "--out", out])
    assert code == 2 and len(err) == 1, err
    assert ("--protocol" if which == "open" else "packing") in err[0], err  # the first difference
    assert sorted(os.listdir(out)) == ["checkpoint.npz"]


def test_checkpoint_records_the_run_and_the_packing(checkpointed, packing):
    from granular_jax.cli.dem import run_params, resumed_law
    from granular_jax.dem.files import packing_hash, read_npz
    from granular_jax.dem.run_files import check_resume
    _, meta = read_npz(os.path.join(checkpointed, "checkpoint.npz"))
    run = meta["run"]
    assert run["protocol"] == "start" and run["rate_deg_s"] == 10.0 and run["packing_kind"] == "periodic"
    assert run["packing_sha256"] == packing_hash(read_npz(packing)[0])
    for key in ("threshold_m_s", "angle_deg", "window_s", "duration_s", "stiffness_scale", "dt_over_tcol", "float32"):
        assert key in run, key
    # the same flags (and the allowed changes) pass
    ck = os.path.join(checkpointed, "checkpoint.npz")

    class A:
        protocol, rate, window, duration, preflow, steady_window = "start", 10.0, 0.05, 2.0, 10.0, 1.0
        preflow_min, steady_tol, stiffness_scale, dt, float32 = 0.0, run["steady_tol"], None, None, False
    A.packing, A.window = packing, run["window_s"]
    A.preflow, A.steady_window, A.preflow_min = run["preflow_s"], run["steady_window_s"], run["preflow_min_s"]
    check_resume(ck, packing, dict(run_params(A, "start", run["angle_deg"], run["threshold_m_s"]), **resumed_law(A)))


# ------------------------------------------------------------------------------ 8. the dtype cache


def test_float32_then_float64_tables_in_one_process():
    """The table build is cached per shapes: a float32 system and then a float64 one of the
    same shapes (no history: a fresh pour) must each get tables of their own dtype (the cache
    once served the float32 build, whose base springs are float32 zeros, to the float64 run:
    'while_loop body ... contacts.bshear float32[14] vs float64[14]')."""
    import jax
    import jax.numpy as jnp

    from granular_jax.dem.prepare import build_chute
    from granular_jax.dem.sim import new_sim
    from granular_jax.dem.system import Law, Units
    from granular_jax.params import Contact, Material
    from granular_jax.protocol import Protocol

    mat, con = Material(), Contact()
    for dtype in (jnp.float32, jnp.float64):
        chute, pos = build_chute(5, 6, 0, dtype=dtype)
        law = Law.from_si(con, mat, 0.1, 1000.0).astype(dtype)
        protocol = jax.tree_util.tree_map(lambda a, dt=dtype: jnp.asarray(a, dt), Protocol.constant(0.0))
        sim = new_sim(pos, jnp.zeros_like(pos), jnp.zeros(chute.n, dtype), chute, law, protocol, Units.of(mat))
        c = sim.state.contacts
        for name in ("bshear", "hshear", "r_sum", "ref_pos"):
            assert getattr(c, name).dtype == jnp.dtype(dtype), (dtype, name, getattr(c, name).dtype)


# ------------------------------------------------------------------------------ 9. the LAMMPS hint


def test_missing_lmp_names_the_extra(monkeypatch):
    import granular_jax.dem.lammps.runner as runner
    monkeypatch.setattr(runner.shutil, "which", lambda *a, **k: None)
    for name, package in (("lmp", "lammps"), ("mpiexec", "mpich")):
        with pytest.raises(ModuleNotFoundError) as e:
            runner.executable(name, package)
        assert "granular-jax[lammps]" in str(e.value) and e.value.name == package
        assert "pip install lammps" not in str(e.value) and "pip install mpich" not in str(e.value)

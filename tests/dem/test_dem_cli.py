"""DEM command line: bad input exits 2 with one line and writes nothing; SIGKILL + resume
reproduces the uninterrupted final state bit for bit."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from granular_jax.cli import main
from granular_jax.io import read_csv

BAD = [
    ["prepare", "--h", "-5", "--out", "{d}/p"],
    ["prepare", "--h", "2", "--out", "{d}/p"],
    ["prepare", "--lx", "0", "--out", "{d}/p"],
    ["prepare", "--dt", "0.9", "--out", "{d}/p"],
    ["prepare", "--stiffness-scale", "-1", "--out", "{d}/p"],
    ["run", "{d}/notapacking.npz", "--out", "{d}/r"],
    ["run", "{d}/garbage.npz", "--out", "{d}/r"],
]


@pytest.mark.parametrize("argv", BAD)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(argv, tmp_path, capsys):
    (tmp_path / "garbage.npz").write_bytes(b"not a zip")
    before = sorted(os.listdir(tmp_path))
    rc = main(["dem"] + [a.format(d=tmp_path) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("granular-jax: error: ")
    assert sorted(os.listdir(tmp_path)) == before


def test_run_bad_numbers_on_real_packing(small_packing, tmp_path, capsys):
    path, _ = small_packing
    for extra in (["--protocol", "sideways"], ["--rate", "-1"], ["--dt", "2"], ["--duration", "0"],
                  ["--protocol", "stop", "--preflow", "0.5", "--steady-window", "1"], ["--steady-window", "-1"]):
        rc = main(["dem", "run", path, "--out", str(tmp_path / "r")] + extra)
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1, extra
        assert not (tmp_path / "r").exists()


def _run(args, cache):
    # a compilation cache shared by the three processes (the same programs): only the
    # first compiles; cached executables are the very same code, so results are unchanged
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return subprocess.Popen([sys.executable, "-c", "import sys; from granular_jax.cli import main; sys.exit(main())",
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)


def _checkpoint_step(ck):
    try:
        with np.load(ck) as z:
            return int(z["step"])
    except Exception:  # not written yet (the write is atomic: never half a file)
        return -1


def test_sigkill_and_resume_gives_the_same_final_state(small_packing, tmp_path):
    """The interrupted run (a subprocess, a checkpoint after every chunk) is killed once a
    checkpoint lies in the steady window (the second half of 0.06 s), and resumed in a new
    process; the uninterrupted run runs in this process
    meanwhile (the same program on the same machine). Final state, time series and the
    steady profiles (summed before and after the kill) must agree bit for bit."""
    path, _ = small_packing
    from granular_jax.dem.files import load_sim
    from granular_jax.dem.sim import steps_for
    total = steps_for(load_sim(path)[0], 0.06)
    common = ["dem", "run", path, "--protocol", "steady", "--angle", "22", "--duration", "0.06", "--quiet"]
    cache = tmp_path / "jax_cache"
    part_dir = tmp_path / "part"
    part = _run(common + ["--out", str(part_dir), "--checkpoint-every", "1e-9"], cache)
    ck = part_dir / "checkpoint.npz"
    t0 = time.time()
    while _checkpoint_step(ck) < 0.6 * total and time.time() - t0 < 600 and part.poll() is None:
        time.sleep(0.01)
    part.send_signal(signal.SIGKILL)
    part.wait()
    assert 0.6 * total <= _checkpoint_step(ck) < total, part.communicate()
    assert not (part_dir / "result.json").exists()  # really killed mid-run
    res = _run(common + ["--out", str(part_dir), "--resume"], cache)
    assert main(common + ["--out", str(tmp_path / "full"), "--checkpoint-every", "1000"]) == 0
    out, err = res.communicate(timeout=300)
    assert res.returncode == 0, err.decode()[-2000:]
    with np.load(tmp_path / "full" / "final.npz") as a, np.load(part_dir / "final.npz") as b:
        for k in ("pos", "vel", "omega", "force", "torque", "shear", "idx", "step"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    ta = np.loadtxt(tmp_path / "full" / "timeseries.csv", delimiter=",", skiprows=1)
    tb = np.loadtxt(part_dir / "timeseries.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(ta, tb)
    pa = read_csv(str(tmp_path / "full" / "profiles.csv"))
    pb = read_csv(str(part_dir / "profiles.csv"))
    assert len(pa["z_m"]) > 5 and list(pa) == list(pb)
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)


def test_blowup_exits_3_naming_the_checkpoint(small_packing, tmp_path, capsys):
    """A grain launched upwards leaves the box: BlowUpError, exit 3, one line naming the
    checkpoint of the last good chunk; no result, series or final state is written."""
    import equinox as eqx

    from granular_jax.dem.files import load_checkpoint, load_sim, save_state
    path, _ = small_packing
    sim, meta, _ = load_sim(path)
    sim = sim.replace(state=eqx.tree_at(lambda s: s.vel, sim.state, sim.state.vel.at[-1, 1].set(20.0)))
    bad = str(tmp_path / "launched.npz")
    save_state(bad, sim, meta)
    out = tmp_path / "r"
    rc = main(["dem", "run", bad, "--protocol", "steady", "--angle", "22", "--duration", "0.1", "--quiet",
               "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 3 and len(err.splitlines()) == 1, err
    assert "blew up" in err and str(out / "checkpoint.npz") in err
    assert sorted(os.listdir(out)) == ["checkpoint.npz"]
    load_checkpoint(str(out / "checkpoint.npz"))  # a consistent state to inspect or resume


def test_stop_run_whose_preflow_never_steadies_exits_2_naming_the_limit(small_packing, tmp_path, capsys):
    """The settled packing at 8 deg does not flow: the pre-flow of a stop ramp hits --preflow
    and the run fails with one line naming the limit and the drift (no ramp, no result)."""
    path, _ = small_packing
    out = tmp_path / "r"
    rc = main(["dem", "run", path, "--protocol", "stop", "--angle", "8", "--preflow", "0.05", "--steady-window",
               "0.02", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert "not steady within its limit of 0.05 s" in err and "drift" in err and "--preflow" in err
    assert not (out / "result.json").exists() and (out / "checkpoint.npz").exists()

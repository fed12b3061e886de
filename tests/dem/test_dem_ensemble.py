"""``dem run`` with several packings: one vmapped ensemble whose members are the single runs
(to round-off over a short run), whose result holds every member and their mean, and whose
ramp resumed from its checkpoint ends bit for bit as the uninterrupted one."""

import json
import os

import numpy as np

from granular_jax.cli import main
from granular_jax.io import read_csv

RAMP = ["--protocol", "start", "--rate", "20", "--quiet"]


def _final(path):
    with np.load(path) as z:
        return {k: z[k] for k in ("pos", "vel", "omega", "force", "shear", "idx", "step")}


def test_ensemble_members_are_the_single_runs_and_resume_bit_for_bit(packing_pair, tmp_path):
    pks = list(packing_pair)
    ens, part = tmp_path / "ens", tmp_path / "part"
    assert main(["dem", "run", *pks, *RAMP, "--duration", "0.1", "--out", str(ens)]) == 0
    for k, pk in enumerate(pks):
        single = tmp_path / f"single{k}"
        assert main(["dem", "run", pk, *RAMP, "--duration", "0.1", "--out", str(single)]) == 0
        a, b = _final(ens / f"p{k}" / "final.npz"), _final(single / "final.npz")
        assert int(a["step"]) == int(b["step"]) > 0
        # the vmapped program sums in another order: the members leave their single runs by
        # round-off only (4e-14 d after 0.02 s, 4e-13 d after 0.2 s measured), far below a grain
        np.testing.assert_allclose(a["pos"], b["pos"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(a["vel"], b["vel"], rtol=0, atol=1e-10)
        ta, tb = read_csv(str(ens / f"p{k}" / "timeseries.csv")), read_csv(str(single / "timeseries.csv"))
        np.testing.assert_array_equal(ta["t_s"], tb["t_s"])
        np.testing.assert_allclose(ta["u_top_m_s"], tb["u_top_m_s"], rtol=1e-7, atol=1e-12)
    res = json.load(open(ens / "result.json"))
    assert res["detected"] == [False, False] and res["theta_start_deg"] == [None, None]
    assert len(res["parameters"]["packing_sha256"]) == 2 and res["parameters"]["packing"] == pks
    assert sorted(os.listdir(ens)) == ["checkpoint.npz", "p0", "p1", "result.json"]

    # cut at 0.05 s (the run ends there, its checkpoint kept), resumed with the longer duration
    assert main(["dem", "run", *pks, *RAMP, "--duration", "0.05", "--out", str(part)]) == 0
    assert main(["dem", "run", *pks, *RAMP, "--duration", "0.1", "--out", str(part), "--resume"]) == 0
    for k in range(2):
        a, b = _final(ens / f"p{k}" / "final.npz"), _final(part / f"p{k}" / "final.npz")
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert (ens / f"p{k}" / "timeseries.csv").read_text() == (part / f"p{k}" / "timeseries.csv").read_text()


def test_ensemble_summary_is_the_members_mean_and_spread():
    from granular_jax.cli.dem import ensemble_summary
    s = ensemble_summary(dict(theta_start_deg=[20.0, 22.0, None, 24.0], u_top_m_s=[0.5, float("nan")]))
    assert s["theta_start_deg"] == dict(mean=22.0, std=2.0, n=3)
    assert s["u_top_m_s"] == dict(mean=0.5, std=None, n=1)


def test_ensemble_of_unlike_packings_exits_2_with_one_line(packing_pair, tmp_path, capsys):
    from granular_jax.dem.files import read_npz
    pk0, pk1 = packing_pair
    arrays, meta = read_npz(pk1)
    other = str(tmp_path / "stiffer.npz")
    np.savez(other, **arrays, meta=np.array(json.dumps(dict(meta, stiffness_scale=10.0))))
    for argv, words in ((["dem", "run", pk0, other, "--out", str(tmp_path / "r")], "stiffness_scale"),
                        (["dem", "run", pk0, pk1, "--protocol", "erosion", "--out", str(tmp_path / "r")], "one")):
        rc = main(argv)
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and words in err, err
        assert not (tmp_path / "r").exists()

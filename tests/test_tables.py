"""Flow-curve tables: round trip and the one-line errors of issue 4."""

import numpy as np
import pytest

from granular_jax.tables import LOCAL_COLUMNS, RUNS_COLUMNS, read_local, read_runs, write_local, write_runs


def _runs(n=4, steady=True):
    return [dict(run=i, angle_deg=20.0 + i, h_over_d=20.0, d_m=7.5e-4, u_top_m_s=0.1 * (i + 1),
                 u_top_std_m_s=0.01, phi=0.52, steady=steady, extra="x") for i in range(n)]


def test_round_trip(tmp_path):
    p = tmp_path / "runs.csv"
    write_runs(str(p), _runs())
    cols = read_runs(str(p), min_points=2)
    assert set(RUNS_COLUMNS) <= set(cols)
    np.testing.assert_allclose(cols["angle_deg"], [20, 21, 22, 23])
    assert cols["steady"].dtype == bool and cols["steady"].all() and cols["flowing"].sum() == 4
    q = tmp_path / "local.csv"
    write_local(str(q), dict(run=[0, 0, 1], z_over_d=[1.0, 2.0, 1.0], I=[0.1, 0.2, 0.3], mu=[0.3, 0.4, 0.5],
                             phi=[0.5, 0.5, 0.5]))
    loc = read_local(str(q), min_points=2)
    assert set(LOCAL_COLUMNS) <= set(loc) and loc["valid"].sum() == 3


def test_flags_and_zero_velocity_not_used(tmp_path):
    rows = _runs()
    rows[0]["steady"] = False
    rows[1]["u_top_m_s"] = 0.0
    p = tmp_path / "runs.csv"
    write_runs(str(p), rows)
    np.testing.assert_array_equal(read_runs(str(p))["flowing"], [False, False, True, True])


def test_local_bins_of_unsteady_runs_not_used(tmp_path):
    q = tmp_path / "local.csv"
    write_local(str(q), dict(run=[0, 0, 1], z_over_d=[1.0, 2.0, 1.0], I=[0.1, 0.2, 0.3], mu=[0.3, 0.4, 0.5],
                             phi=[0.5, 0.5, 0.5], steady=[True, True, False]))
    np.testing.assert_array_equal(read_local(str(q))["valid"], [True, True, False])
    write_local(str(q), dict(run=[1], z_over_d=[1.0], I=[0.3], mu=[0.5], phi=[0.5], steady=[False]))
    with pytest.raises(ValueError, match="from steady runs"):
        read_local(str(q))


@pytest.mark.parametrize("case, message", [
    ("missing", "missing column(s) u_top_std_m_s"),
    ("noflow", "no flowing steady runs"),
    ("few", "fewer than the 3 parameters"),
    ("angle", "angle_deg"),
])
def test_errors_are_one_line(tmp_path, case, message):
    rows = _runs(2, steady=case != "noflow")
    if case == "missing":
        for r in rows:
            del r["u_top_std_m_s"]
    if case == "angle":
        rows[0]["angle_deg"] = 95.0
    p = tmp_path / "runs.csv"
    from granular_jax.io import write_csv

    write_csv(str(p), rows)
    with pytest.raises(ValueError) as e:
        read_runs(str(p), min_points=3 if case == "few" else 1)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_write_checks_columns(tmp_path):
    with pytest.raises(ValueError, match="missing column"):
        write_local(str(tmp_path / "l.csv"), [dict(run=0, I=0.1)])
    assert not (tmp_path / "l.csv").exists()


def test_empty_local_table_keeps_its_header(tmp_path):
    q = tmp_path / "local.csv"
    write_local(str(q), [])
    assert q.read_text().strip() == ",".join(LOCAL_COLUMNS)

"""The tests taken out of CI's default run for time, run as they are (pytest --runslow).

CI (``.ci/run``: 2 cores, no GPU) took 953 s at session 12's landing (559 s two sessions
before, the same tests: this project's machines got slower; A/B of the old code on the same
machine gives the same times). About 70 % of the suite is XLA compiling the DEM's programs
(measured with jax.monitoring, 2026-12-22: 1091 s of 2244 worker-s in-process, the rest of
the notebooks' and commands' processes likewise), so in session 13 the six that compile most
(about 550 of the suite's 1730 worker-s) were marked ``out_of_ci`` (CI then took 732 s), and
in session 14 eight more (about 360 worker-s on this VM): the debias command's full fit and
the transient calibration command's (their error paths stay in CI, and the transient
calibration's API recovery), the noisy debias recovery (the noiseless one stays), the flowing
layer's contacts under the driver's schedule (the fresh-table and affine-bound checks stay),
flow_until_balanced's window and resume tests (the flow-curve campaign's own tests stay), and
the continuum and calibration notebooks (their content is test_continuum.py's, test_sweep.py's
and test_calibrate.py's). They run here instead, unchanged (the debias notebook's content is
also test_debias.py's; the DEM notebook's is pour, steady and ramps, tested in tests/dem).
Session 14's landing still took 704 s on CI, so in session 15 four more (48 worker-s on session 15's VM):
debias's gradient check and its unconstrained-data warning (the threshold angle's gradients stay
in test_continuum.py, the calibration's in test_calibrate.py, the noiseless debias recovery in
CI), test_checks.py's finite gradient wrt mu_s through the checks (test_continuum.py's gradient
test differentiates the same checked solve wrt mu_s, beta and h against finite differences) and
the four-device sweep (the two-process sweep, two devices, stays):

    python benchmarks/slow_tests.py            # these eighteen, two workers
    python benchmarks/slow_tests.py --all      # every slow test of the suite (long)

Prints ``key: value`` lines: one per test (passed / failed / skipped) and the totals;
exit status that of pytest.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--all", action="store_true", help="every slow test too, not only the eighteen out of CI")
    ap.add_argument("--workers", type=int, default=2, help="pytest-xdist workers (default 2)")
    a = ap.parse_args(argv)
    if a.workers < 1:
        print("slow_tests: error: --workers must be >= 1", file=sys.stderr)
        return 2
    report = os.path.join(ROOT, ".pytest_cache", "slow_tests.xml")
    os.makedirs(os.path.dirname(report), exist_ok=True)
    marks = "slow or out_of_ci" if a.all else "out_of_ci"
    cmd = [sys.executable, "-m", "pytest", "-q", "--runslow", "-n", str(a.workers), f"--junitxml={report}", "-m", marks]
    t0 = time.time()
    rc = subprocess.call(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.time() - t0
    counts = {"passed": 0, "failed": 0, "skipped": 0}
    for case in ET.parse(report).getroot().iter("testcase"):
        status = ("failed" if case.find("failure") is not None or case.find("error") is not None
                  else "skipped" if case.find("skipped") is not None else "passed")
        counts[status] += 1
        name = f"{case.get('classname', '').replace('.', '/')}.py::{case.get('name')}"
        print(f"{name}: {status} ({float(case.get('time', 0)):.1f} s)")
    for k, v in counts.items():
        print(f"{k}: {v}")
    print(f"wall_s: {wall:.0f}")
    return rc


if __name__ == "__main__":
    sys.exit(main())

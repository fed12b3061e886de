"""The process runner: ``lmp`` (serial, or ``mpiexec -n N``) in an export directory, with a
progress bar read from its thermo output (:func:`run`), and the check that the executables exist
(:func:`executable`: LAMMPS is the optional extra ``granular-jax[lammps]``)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

from tqdm import tqdm

from ...tables import read_json
from .export import EXPORT, INPUT

EXTRA = "granular-jax[lammps]"


class LammpsError(RuntimeError):
    """LAMMPS ended with an error; the message carries its ERROR line."""


def executable(name: str = "lmp", package: str = "lammps") -> str:
    """Path of ``lmp`` (or ``mpiexec``): on PATH or next to the Python executable. Raises
    ModuleNotFoundError naming the package (the CLI turns it into exit 2) and the extra."""
    found = shutil.which(name) or shutil.which(name, path=os.path.dirname(sys.executable))
    if found is None:
        raise ModuleNotFoundError(f"{name} not found: LAMMPS runs need the optional extra, pip install "
                                  f"'{EXTRA}' (the lammps and mpich wheels)", name=package)
    return found


_STEP = re.compile(r"^\s*(\d+)\s+[-+0-9.eE]+")


def run(directory: str, np_: int = 1, *, progress: bool = True, omp_threads: int = 1, extra_args=(),
        input: str = INPUT) -> str:
    """Run ``lmp -in in.lmp`` in ``directory`` (``mpiexec -n np_`` for np_ > 1), with a tqdm
    bar over the exported steps read from the thermo lines; returns the log path. Raises
    :class:`LammpsError` with LAMMPS's ERROR line if it fails."""

    desc = read_json(os.path.join(directory, EXPORT), what="lammps run")
    if int(np_) < 1:
        raise ValueError(f"np must be >= 1, got {np_}")
    lmp = executable("lmp", "lammps")
    log = "log.lammps" if input == INPUT else f"log.{os.path.splitext(input)[0]}.lammps"
    cmd = [lmp, "-in", input, "-log", log, "-nocite"] + list(extra_args)
    if int(np_) > 1:
        cmd = [executable("mpiexec", "mpich"), "-n", str(int(np_))] + cmd
    env = dict(os.environ, OMP_NUM_THREADS=str(int(omp_threads)))
    total = int(desc["steps_run"]) + int(round(desc["preflow_s"] / (desc["law"]["dt"] * desc["units"]["time"])))
    bar = tqdm(total=total, unit="step", disable=not progress, file=sys.stderr, desc="lammps")
    tail, done, offset, last = [], 0, 0, 0
    with subprocess.Popen(cmd, cwd=directory, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=env) as proc:
        for line in proc.stdout:
            tail = (tail + [line.rstrip()])[-40:]
            if line.startswith("Step"):
                offset, last = done, 0
            m = _STEP.match(line)
            if m:
                step = int(m.group(1))
                if step >= last:
                    bar.update(offset + step - done)
                    done, last = offset + step, step
        rc = proc.wait()
    bar.close()
    if rc != 0 or not any("granular_jax: done" in t for t in tail):
        err = next((t for t in tail if t.startswith("ERROR")), tail[-1] if tail else f"exit status {rc}")
        raise LammpsError(f"LAMMPS failed in {directory!r}: {err}")
    return os.path.join(directory, log)

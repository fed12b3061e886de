"""LAMMPS (GRANULAR package) as the second engine of the same chute: export, run, import.

:mod:`.export` writes a packing (or a :class:`~granular_jax.dem.sim.Sim`) as a LAMMPS data
file and an input script that runs the protocol of ``dem run``; :mod:`.runner` starts ``lmp``
(serial or ``mpiexec -n``) with a progress bar read from its thermo output; :mod:`.importer`
turns its output into the files ``dem run`` writes (``timeseries.csv``, ``result.json``,
``profiles.csv``: :mod:`granular_jax.tables`, :func:`granular_jax.dem.files.write_profiles`);
:mod:`.engine` runs the campaigns of :mod:`granular_jax.dem.flowcurve` on LAMMPS
(:class:`LammpsEngine`).

The mapping (our internal units are LAMMPS ``units lj``: length d, time sqrt(d/g), mass
rho d^3, so dt, k_n, gamma_n... are the numbers of :class:`~granular_jax.dem.system.Law`):

- frame: our (x, z) is LAMMPS's (x, y) (``dimension 2``); our rotation about +y is a
  rotation about -z there, so omega_lammps = -omega (and torques likewise);
- grains: ``atom_style sphere``, density 1 and the diameter: LAMMPS keeps the 3D sphere mass
  (pi/6) d_i^3 in 2D, and ``fix nve/sphere`` uses I = 0.4 m r^2, as we do (checked by
  :func:`check_masses` on the exported file); the base is type 2, ``fix freeze`` (its
  contacts then use the mobile grain's mass as m_eff, as our 1/m = 0) and its own pairs are
  excluded from the neighbour lists (we have no base-base contacts);
- contact law (eqs A3-A5): ``pair_style gran/hooke/history k_n k_t gamma_n 0 mu* 0``
  (``pair = "hooke"``, the default): F_n = k_n delta - gamma_n m_eff u_n (no clipping), the
  Coulomb cap mu* |F_n| on the elastic + damping normal force, the spring reset to the limit
  on sliding, lever arm R_i, as ours. One difference remains: it *projects* the spring onto
  the new tangent plane each step (its length shrinks by cos(dphi), a relative dphi^2/2 per
  step, dphi the rotation of the pair in one step), where eq A5 in 2D rotates it at constant
  length (our scalar s += u_t dt). ``pair = "granular"`` (``pair_style granular``, hooke +
  ``linear_history`` + ``damping mass_velocity``) rotates at constant length as we do but
  puts the tangential force at R_i - delta/2 (torque lever arm), a relative delta/(2R)
  difference that is far larger (tests/dem/test_lammps.py measures both);
- integrator: LAMMPS velocity Verlet (``fix nve/sphere``) is ours: half kick, drift, forces
  from the half-step velocities, half kick;
- gravity: ``fix gravity 1 vector sin(theta) -cos(theta) 0`` with theta(t) from
  :class:`~granular_jax.protocol.Protocol` evaluated every step at t = step dt (forces at
  step n+1 use theta((n+1) dt), as ours);
- u_top (:func:`granular_jax.dem.measure.u_top`): x bins of L_x/round(L_x) (``compute
  chunk/atom``), the local top max(z_i + R_i) per bin, surface grains within 1 d of it, the
  mean of the per-bin mean velocities over occupied bins, sampled every ``sample_every``
  steps; the detection average over :data:`~granular_jax.protocol.DETECT_WINDOW_S` is a
  trailing ``fix ave/time ... ave window M`` and ``fix halt`` ends a ramp when it crosses
  the threshold or |theta| passes :data:`~granular_jax.protocol.THETA_LIMIT_DEG`;
- history: a LAMMPS data file cannot carry contact springs, so a run starts with fresh
  springs (s = 0; ``fresh_springs`` in export.json): :func:`fresh_springs` gives our engine
  the same start (studies/lammps_engine/README.md: what that costs);
- a stop ramp's pre-flow is a fixed ``preflow_s`` at theta0 (no steadiness test inside
  LAMMPS): import runs the steadiness test of ``dem run`` on it and records its drift.

Restart files: ``restart.*`` every ``restart_every`` steps and ``final.restart``.
"""

from .engine import LammpsEngine as LammpsEngine, ladder_run as ladder_run, ramp_from_restart as ramp_from_restart
from .engine import steady_top as steady_top
from .export import DATA as DATA, EXPORT as EXPORT, INPUT as INPUT, PAIR_STYLES as PAIR_STYLES, SERIES as SERIES
from .export import export as export, fresh_springs as fresh_springs, input_script as input_script
from .export import write_data as write_data
from .importer import (
    check_masses as check_masses,
    frames_to_state as frames_to_state,
    import_run as import_run,
    lammps_series_si as lammps_series_si,
    read_dump as read_dump,
    read_series as read_series,
    sim_from_frame as sim_from_frame,
    snapshot_profiles as snapshot_profiles,
    trailing_steady_series as trailing_steady_series,
)
from .runner import EXTRA as EXTRA, LammpsError as LammpsError, executable as executable, run as run

"""2D frictional DEM of the periodic chute (paper section II.A, Appendix A, Table I) on jax-md.

Modules: ``system`` (grains, box, internal units, contact law in internal units),
``contact`` (eqs A3-A5 for one slot), ``neighbors`` (jax-md tables, pair-matched history,
overflow), ``integrate`` (velocity Verlet in scan blocks), ``prepare`` (base, pour,
24 deg flow, 8 deg settle), ``runs`` (driver, start/stop/steady, batches), ``measure``
(u_top, profiles, stress), ``io`` (packings, checkpoints, snapshots), ``plot``, ``cli``.

Solid fraction everywhere is the 3D-equivalent phi = (grain mass per x-z area)/(rho d).
"""

from .contact import contact_forces as contact_forces
from .integrate import State as State, energy as energy, run_blocks as run_blocks
from .io import load_sim as load_sim, save_state as save_state, write_xyz as write_xyz
from .measure import profiles as profiles, u_top as u_top
from .neighbors import Contacts as Contacts, History as History, allocate as allocate
from .prepare import build_chute as build_chute, grain_count as grain_count, pour as pour, prepare as prepare
from .runs import (
    BlowUpError as BlowUpError,
    Sim as Sim,
    advance as advance,
    bagnold_fit as bagnold_fit,
    constant_angle as constant_angle,
    ensemble_ramp as ensemble_ramp,
    ensemble_steady as ensemble_steady,
    new_sim as new_sim,
    ramp as ramp,
    series_si as series_si,
    stack_members as stack_members,
    stack_sims as stack_sims,
    steady_measure as steady_measure,
)
from .system import Chute as Chute, Law as Law, Units as Units

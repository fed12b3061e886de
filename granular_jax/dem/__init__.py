"""2D frictional DEM of the periodic chute (paper section II.A, Appendix A, Table I) on jax-md.

Modules, one concept each. The model: ``settings`` (every default: :class:`Settings`),
``system`` (grains, box, internal units, the contact law in internal units), ``contact``
(eqs A3-A5 for one slot), ``neighbors`` (jax-md tables, pair-matched history, overflow),
``integrate`` (velocity Verlet in scan blocks). A run: ``sim`` (:class:`Sim`, the state of
one run or a batch), ``driver`` (:func:`advance` chunk by chunk, overflow and stale tables,
:func:`restart`), ``errors``, ``series`` (:func:`series_si`), ``progress``, ``ramps``
(start / stop until detection), ``steady`` (the steady measurement and the steadiness
tests), ``batch`` (packings as one vmapped batch), ``protocol_run`` (:func:`run_protocol`,
the stages of ``dem run``), ``prepare`` (base, pour, 24 deg flow, 8 deg settle),
``open_chute`` (the laboratory's open chute and its erosion run). Measurement: ``measure``
(u_top, profiles, stress, bulk and surface, steady statistics, the Bagnold fit). Files:
``files`` (packings, checkpoints, snapshots, profiles.csv), ``run_files`` (the files of one
``dem run``), ``stages`` (resumable campaign stages). Campaigns: ``flowcurve`` (flow curves
and start/stop angle sets, for either engine), ``plot``, and LAMMPS as a second engine
(``lammps``; it needs the extra ``[lammps]`` only to run). The command line is
:mod:`granular_jax.cli.dem`; the protocols and detection are :mod:`granular_jax.protocol`,
the tables :mod:`granular_jax.tables`.

Solid fraction everywhere is the 3D-equivalent phi = (grain mass per x-z area)/(rho d).
"""

from .batch import batch_sims as batch_sims, ensemble_steady as ensemble_steady, member as member
from .batch import stack_members as stack_members
from .driver import advance as advance, restart as restart
from .errors import BlowUpError as BlowUpError, NotSteadyError as NotSteadyError
from .files import load_checkpoint as load_checkpoint, load_sim as load_sim, save_checkpoint as save_checkpoint
from .files import save_state as save_state, write_xyz as write_xyz
from .flowcurve import flow_curve as flow_curve, start_stop_angles as start_stop_angles
from .measure import (
    bagnold_fit as bagnold_fit,
    bulk as bulk,
    profiles as profiles,
    steady_stats as steady_stats,
    surface_height as surface_height,
    u_top as u_top,
)
from .prepare import at_rest as at_rest, pour as pour, prepare as prepare, prepare_packings as prepare_packings
from .progress import Progress as Progress
from .protocol_run import run_protocol as run_protocol
from .ramps import ramp as ramp
from .series import series_si as series_si
from .settings import Settings as Settings
from .sim import Sim as Sim, new_sim as new_sim
from .steady import (
    flow_until_balanced as flow_until_balanced,
    flow_until_steady as flow_until_steady,
    steady_measure as steady_measure,
    trailing_steady as trailing_steady,
)
from .system import Chute as Chute, Law as Law, Units as Units

"""The 1D depth-resolved mu(I) continuum model of the chute (paper section II.B, eqs 1-5)."""

from .model import ChuteArgs as ChuteArgs, implicit_step as implicit_step, steady_state as steady_state
from .ramps import (
    RampResult as RampResult,
    SolverOptions as SolverOptions,
    chute_args as chute_args,
    flow_development as flow_development,
    history as history,
    relax as relax,
    surface_velocity as surface_velocity,
    threshold_angle as threshold_angle,
)
from .solver import ViscoplasticEuler as ViscoplasticEuler

"""The 1D depth-resolved mu(I) continuum model of the chute (paper section II.B, eqs 1-5)."""

from .model import ChuteArgs as ChuteArgs, implicit_step as implicit_step, steady_state as steady_state
from .erosion import (
    ChuteGeometry as ChuteGeometry,
    ChuteOptions as ChuteOptions,
    ErosionResult as ErosionResult,
    chute_protocol as chute_protocol,
    drainage as drainage,
    erosion_history as erosion_history,
    erosion_repeat as erosion_repeat,
    erosion_run as erosion_run,
    erosion_sweep as erosion_sweep,
    h_stop_kinematic as h_stop_kinematic,
)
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

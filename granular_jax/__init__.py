"""granular_jax: how much of a measured start/stop angle of repose is protocol inertia.

A 1D depth-resolved mu(I) continuum model (diffrax), a 2D frictional DEM (jax-md) of the
same periodic chute, and differentiable calibration between them. SI units at every
public boundary. The library never changes global JAX configuration; call
``jax.config.update("jax_enable_x64", True)`` yourself for float64 (the CLI does).
"""

from importlib.metadata import PackageNotFoundError, version

from .params import Contact as Contact, Material as Material, Rheology as Rheology
from .protocol import Protocol as Protocol
from .rheology import (
    PouliquenForterre as PouliquenForterre,
    critical_thickness as critical_thickness,
    critical_thickness_deg_reading as critical_thickness_deg_reading,
    inertia_rate_threshold as inertia_rate_threshold,
    inertial_number as inertial_number,
    steady_surface_velocity as steady_surface_velocity,
    steady_velocity as steady_velocity,
    theta_start_qs as theta_start_qs,
    theta_stop_qs as theta_stop_qs,
)

try:
    __version__ = version("granular-jax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+local"

"""radarslam.frontend: dual-mode FMCW ADC cubes -> stationary 2D point scans + radar ego-velocity.

Steps (DESIGN.md, issue 3): range-Doppler 2D FFT (:mod:`.range_doppler`), CFAR
(:mod:`.cfar`), TDM-MIMO virtual array (:mod:`.mimo`), Friedlander array interpolation
(:mod:`.interpolation`), Bartlett/Capon/MUSIC azimuth (:mod:`.angle`), dual-mode fusion
(:mod:`.fusion`), ego-velocity RANSAC (:mod:`.ego_velocity`); :class:`DualModeFrontend` runs them.
numpy + scipy only.
"""

from radarslam.radar import ModeConfig, RadarConfig

from .config import (
    AngleConfig,
    CfarConfig,
    EgoVelocityConfig,
    FrontendConfig,
    FusionConfig,
    InterpolationConfig,
    RangeDopplerConfig,
)
from .ego_velocity import EgoVelocityResult, classify_stationary, estimate_ego_velocity
from .pipeline import DualModeFrontend, ModeProducts, Scan

__all__ = [
    "RadarConfig",
    "ModeConfig",
    "DualModeFrontend",
    "FrontendConfig",
    "Scan",
    "ModeProducts",
    "estimate_ego_velocity",
    "EgoVelocityResult",
    "classify_stationary",
    "RangeDopplerConfig",
    "CfarConfig",
    "InterpolationConfig",
    "AngleConfig",
    "FusionConfig",
    "EgoVelocityConfig",
]

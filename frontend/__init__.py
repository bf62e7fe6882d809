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
from .scan import Scan

#: names of the DSP chain (:mod:`.pipeline`: scipy.signal and friends), imported on first use:
#: a laser or point log never runs it
_PIPELINE_NAMES = ("DualModeFrontend", "ModeProducts")


def __getattr__(name: str):
    if name in _PIPELINE_NAMES:
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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

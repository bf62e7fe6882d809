"""radarslam: offline batch 2D SLAM for a dual-mode 62 GHz FMCW MIMO radar.

Layers (imports flow one way): ``radarslam.radar`` and ``radarslam.types`` (shared conventions,
numpy only) -> ``radarslam.datasets`` -> ``radarslam.frontend`` -> ``radarslam.backend`` ->
``radarslam.eval``; ``radarslam.cli`` is a thin layer on top.
"""

__version__ = "0.1.0"

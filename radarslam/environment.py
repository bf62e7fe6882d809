"""The numerical environment a figure was measured in.

Benchmark figures from different environments are not comparable (a newer numpy or finufft moves
the front-end's cost against the bare FFT by a third), so every bench table names the versions it
ran with. Standard library only.
"""

from __future__ import annotations

from importlib import metadata

#: the distributions whose versions decide the numbers radarslam prints
NUMERICAL_PACKAGES = ("numpy", "scipy", "gtsam", "kiss-icp", "finufft", "open3d-cpu")


def package_versions(names: tuple[str, ...] = NUMERICAL_PACKAGES) -> dict[str, str]:
    """{distribution: installed version, or "absent"}."""
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def versions_line(names: tuple[str, ...] = NUMERICAL_PACKAGES) -> str:
    """One line for a table's caption: ``numpy 2.4.6, scipy 1.17.1, ...``."""
    return ", ".join(f"{k} {v}" for k, v in package_versions(names).items())

"""YAML as people write it: ``1e-9`` is a number.

PyYAML implements YAML 1.1, whose floats need a dot (``1.0e-9``): ``1e-9`` and ``5E3`` come back
as strings, and a config or scenario value written that way fails validation with "Input should
be a valid number (got '1e-9')". This loader also resolves YAML 1.2's exponent-only floats; it is
otherwise ``yaml.SafeLoader``. Every YAML that radarslam reads from a person goes through it.
"""

from __future__ import annotations

import re
from typing import Any

import yaml

__all__ = ["YAMLError", "load_yaml"]

YAMLError = yaml.YAMLError


class _Loader(yaml.SafeLoader):
    pass


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def load_yaml(text: str) -> Any:
    """Parse one YAML document safely (no Python objects), exponent-only floats included."""
    return yaml.load(text, Loader=_Loader)

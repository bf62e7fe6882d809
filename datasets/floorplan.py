"""The floor-plan file, ``floorplan.json``: one schema, read and written here for logs, run
folders and the evaluation alike.

Schema version 1 (DESIGN.md, "The seams")::

    {"schema_version": 1,
     "walls":   [{"from": [x, y], "to": [x, y], "material": "concrete"}],
     "objects": [{"kind": "chair", "center": [x, y], "size": [w, h], "yaw_rad": 0.0}]}

Metres and radians, world frame. Scenario files keep degrees for people (``yaw`` in a scenario
YAML); files the code writes use radians under the one key ``yaw_rad``. Files written before the
schema had a version carry the object yaw as ``yaw`` (native logs, radians) or ``yaw_rad`` (run
folders); both read back as radians.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from radarslam.atomic import write_text
from radarslam.errors import LogFormatError
from radarslam.types import FloorPlan, Wall

__all__ = ["FLOORPLAN_SCHEMA_VERSION", "floorplan_from_dict", "floorplan_to_dict", "read_floorplan", "write_floorplan"]

FLOORPLAN_SCHEMA_VERSION = 1


def floorplan_to_dict(fp: FloorPlan) -> dict:
    """The JSON-ready form of a floor plan (schema version 1)."""
    return {
        "schema_version": FLOORPLAN_SCHEMA_VERSION,
        "walls": [
            {
                "from": [float(w.start[0]), float(w.start[1])],
                "to": [float(w.end[0]), float(w.end[1])],
                "material": w.material,
            }
            for w in fp.walls
        ],
        "objects": [
            {"kind": k, "center": [float(c[0]), float(c[1])], "size": [float(s[0]), float(s[1])], "yaw_rad": float(yaw)}
            for (k, c, s, yaw) in fp.objects
        ],
    }


def _pair(v: Any) -> tuple[float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ValueError(f"{v!r} is not a pair of numbers")
    return (float(v[0]), float(v[1]))


def _object_yaw_rad(o: dict) -> float:
    # before schema_version 1 native logs wrote the yaw in radians as "yaw"
    return float(o["yaw_rad"] if "yaw_rad" in o else o.get("yaw", 0.0))


def floorplan_from_dict(data: Any, source: str | Path = "floorplan.json") -> FloorPlan:
    """A floor plan from its JSON form; a malformed one is a LogFormatError naming ``source``."""
    if not isinstance(data, dict):
        raise LogFormatError(source, f"malformed floor plan (a JSON object expected, got {type(data).__name__})")
    version = data.get("schema_version", FLOORPLAN_SCHEMA_VERSION)
    if version != FLOORPLAN_SCHEMA_VERSION:
        raise LogFormatError(source, f"floor plan schema_version {version!r}; this radarslam reads 1")
    try:
        walls = [
            Wall(start=_pair(w["from"]), end=_pair(w["to"]), material=str(w.get("material", "concrete")))
            for w in data["walls"]
        ]
        objects = [
            (str(o["kind"]), _pair(o["center"]), _pair(o["size"]), _object_yaw_rad(o)) for o in data.get("objects", [])
        ]
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise LogFormatError(source, f"malformed floor plan ({type(exc).__name__}: {exc})") from None
    return FloorPlan(walls=walls, objects=objects)


def read_floorplan(path: str | Path) -> FloorPlan:
    """Read ``floorplan.json``; every problem is one LogFormatError naming the file (and line)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LogFormatError(path, "missing") from None
    except json.JSONDecodeError as exc:
        raise LogFormatError(path, f"not valid JSON: {exc.msg}", line=exc.lineno) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LogFormatError(path, f"cannot read: {exc}") from None
    return floorplan_from_dict(data, path)


def write_floorplan(path: str | Path, fp: FloorPlan) -> Path:
    """Write ``floorplan.json`` atomically."""
    return write_text(path, json.dumps(floorplan_to_dict(fp), indent=1) + "\n")

"""Scenario files: a floor plan, clutter, movers, the robot's path and the sensor error models.

Schema: DESIGN.md "Scenario files". Files are in metres, seconds and degrees (what a person
writes); the ``*_rad`` / ``*_radps`` properties give radians for the code. Every validation
problem raises :class:`radarslam.errors.ScenarioError` with one line naming the file, the key path
(e.g. ``robot.segments[2].speed``) and the problem.

Additions to the minimal schema (all optional): ``duration`` (s, default: the end of the last
segment), a ``wait: <s>`` robot segment, ``repeat`` for movers (walk the path back and forth).
"""

from __future__ import annotations

import importlib.resources
import math
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from radarslam.errors import ScenarioError
from radarslam.radar import RadarConfig
from radarslam.yamlio import load_yaml

# numbers must be numbers (a quoted "0.4" is a mistake worth reporting); ints are accepted
Num = Annotated[float, Field(strict=True)]
PosNum = Annotated[float, Field(strict=True, gt=0)]
NonNegNum = Annotated[float, Field(strict=True, ge=0)]
Point2 = tuple[Num, Num]
Pose2 = tuple[Num, Num, Num]

MATERIALS = ("concrete", "drywall", "glass", "metal")
OBJECT_KINDS = ("chair", "cart", "box", "pillar")
MOVER_KINDS = ("person",)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=False)


class WallSpec(_Section):
    """A wall segment in the world frame (m)."""

    from_: Point2 = Field(alias="from")
    to: Point2
    material: Literal["concrete", "drywall", "glass", "metal"] = "concrete"

    @model_validator(mode="after")
    def _nonzero(self) -> "WallSpec":
        if math.hypot(self.to[0] - self.from_[0], self.to[1] - self.from_[1]) < 1e-6:
            raise ValueError(f"zero-length wall (from {list(self.from_)} to {list(self.to)})")
        return self

    @property
    def length_m(self) -> float:
        return math.hypot(self.to[0] - self.from_[0], self.to[1] - self.from_[1])


class FloorPlanSpec(_Section):
    walls: list[WallSpec] = Field(default_factory=list)


class ObjectSpec(_Section):
    """Static clutter: ``size`` is the footprint (m) along the object's own x and y axes."""

    kind: Literal["chair", "cart", "box", "pillar"]
    center: Point2
    size: tuple[PosNum, PosNum] = (0.5, 0.5)
    yaw: Num = 0.0  # deg

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw)


class MoverSpec(_Section):
    """A person walking along a polyline at ``speed`` (m/s) from time ``start`` (s)."""

    kind: Literal["person"] = "person"
    path: list[Point2] = Field(min_length=2)
    speed: PosNum
    start: NonNegNum = 0.0
    repeat: bool = False  # walk back and forth until the end instead of leaving at the end

    @model_validator(mode="after")
    def _path_length(self) -> "MoverSpec":
        length = sum(math.dist(a, b) for a, b in zip(self.path[:-1], self.path[1:]))
        if length < 1e-6:
            raise ValueError("path has zero length")
        return self


_SEGMENT_KINDS = ("straight", "rotate", "arc", "wait")
_SEGMENT_PARAMS = {"straight": {"speed"}, "rotate": {"rate"}, "arc": {"speed", "radius"}, "wait": set()}


class Segment(_Section):
    """One robot motion segment; exactly one of the kinds:

    - ``{straight: length_m, speed: m/s}``
    - ``{rotate: angle_deg (> 0 counter-clockwise), rate: deg/s}``
    - ``{arc: length_m, radius: m (> 0 turns left), speed: m/s}``
    - ``{wait: duration_s}``
    """

    straight: Optional[PosNum] = None
    rotate: Optional[Num] = None
    arc: Optional[PosNum] = None
    wait: Optional[PosNum] = None
    speed: Optional[PosNum] = None
    rate: Optional[PosNum] = None
    radius: Optional[Num] = None

    @model_validator(mode="after")
    def _one_kind(self) -> "Segment":
        kinds = [k for k in _SEGMENT_KINDS if getattr(self, k) is not None]
        if len(kinds) != 1:
            raise ValueError(
                f"a segment needs exactly one of {', '.join(_SEGMENT_KINDS)} (got {', '.join(kinds) or 'none'})"
            )
        kind = kinds[0]
        need = _SEGMENT_PARAMS[kind]
        for p in ("speed", "rate", "radius"):
            given = getattr(self, p) is not None
            if p in need and not given:
                raise ValueError(f"a {kind} segment needs '{p}'")
            if p not in need and given:
                raise ValueError(f"'{p}' is not a parameter of a {kind} segment")
        if kind == "rotate" and self.rotate == 0:
            raise ValueError("rotate angle is zero")
        if kind == "arc" and abs(self.radius) < 1e-6:
            raise ValueError("arc radius is zero (use rotate for a turn in place)")
        return self

    @property
    def kind(self) -> str:
        return next(k for k in _SEGMENT_KINDS if getattr(self, k) is not None)

    def twist(self) -> tuple[float, float, float]:
        """(duration_s, v_mps, w_radps) of this segment: constant speed and yaw rate."""
        kind = self.kind
        if kind == "straight":
            return self.straight / self.speed, self.speed, 0.0
        if kind == "rotate":
            rate = math.radians(self.rate)
            return abs(math.radians(self.rotate)) / rate, 0.0, math.copysign(rate, self.rotate)
        if kind == "arc":
            return self.arc / self.speed, self.speed, self.speed / self.radius
        return self.wait, 0.0, 0.0


class RobotSpec(_Section):
    start: Pose2 = (0.0, 0.0, 0.0)  # x, y (m), yaw (deg)
    radar_mount: Pose2 = (0.15, 0.0, 0.0)  # l_x, l_y (m), yaw (deg) in the robot frame
    segments: list[Segment] = Field(min_length=1)

    @property
    def start_rad(self) -> tuple[float, float, float]:
        return (self.start[0], self.start[1], math.radians(self.start[2]))

    @property
    def radar_mount_rad(self) -> tuple[float, float, float]:
        return (self.radar_mount[0], self.radar_mount[1], math.radians(self.radar_mount[2]))


class _YawRateErrorSpec(_Section):
    """A yaw-rate error: constant bias and white noise, in deg/s in the file."""

    yaw_rate_bias: Num = 0.0  # deg/s
    yaw_rate_sigma: NonNegNum = 0.0  # deg/s

    @property
    def yaw_rate_bias_radps(self) -> float:
        return math.radians(self.yaw_rate_bias)

    @property
    def yaw_rate_sigma_radps(self) -> float:
        return math.radians(self.yaw_rate_sigma)


class OdometryNoiseSpec(_YawRateErrorSpec):
    """Wheel odometry error model: v_meas = v (1 + scale_error) + N(0, speed_sigma),
    w_meas = w + yaw_rate_bias + N(0, yaw_rate_sigma)."""

    scale_error: Annotated[float, Field(strict=True, gt=-1.0)] = 0.0
    speed_sigma: NonNegNum = 0.0  # m/s


class ImuSpec(_YawRateErrorSpec):
    """Gyro: yaw rate at ``rate`` Hz with a constant bias and white noise (deg/s)."""

    rate: PosNum = 100.0


class Scenario(_Section):
    name: str
    seed: Annotated[int, Field(strict=True, ge=0)] = 0
    duration: Optional[PosNum] = None  # s; default: the end of the last robot segment
    floorplan: FloorPlanSpec = Field(default_factory=FloorPlanSpec)
    objects: list[ObjectSpec] = Field(default_factory=list)
    movers: list[MoverSpec] = Field(default_factory=list)
    robot: RobotSpec
    odometry_noise: OdometryNoiseSpec = Field(default_factory=OdometryNoiseSpec)
    wheel_odometry: Annotated[bool, Field(strict=True)] = True
    imu: Optional[ImuSpec] = None
    radar: dict[str, Any] = Field(default_factory=dict)

    _source: str = PrivateAttr(default="<scenario>")

    @property
    def source(self) -> str:
        """The file (or name) this scenario came from, used in error messages."""
        return self._source

    @classmethod
    def from_dict(cls, data: Any, source: str = "<scenario>") -> "Scenario":
        """Validate a parsed YAML mapping. Raises ScenarioError naming source, key and problem."""
        if not isinstance(data, Mapping):
            raise ScenarioError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
        try:
            sc = cls.model_validate(dict(data))
        except ValidationError as exc:
            raise ScenarioError(_one_line(source, exc)) from None
        try:
            _check_radar_overrides(sc.radar)
        except ValueError as exc:
            raise ScenarioError(f"{source}: {exc}") from None
        _check_duration(sc, source)
        sc._source = str(source)
        return sc

    def radar_config(self, base: RadarConfig | None = None) -> RadarConfig:
        """The radar configuration with this scenario's ``radar:`` overrides applied."""
        return (base or RadarConfig.default()).with_overrides(self.radar)

    @property
    def segment_end_s(self) -> float:
        return sum(s.twist()[0] for s in self.robot.segments)

    @property
    def duration_s(self) -> float:
        return float(self.duration) if self.duration is not None else self.segment_end_s


#: the longest scenario radarslam simulates (s): a day of 20 Hz radar frames is 1.7 M frames; a
#: typo such as ``speed: 1.0e-9`` would otherwise ask numpy for hundreds of GiB of sample times
MAX_SCENARIO_DURATION_S = 86_400.0


def _check_duration(sc: Scenario, source: str) -> None:
    """A scenario that would last longer than ``MAX_SCENARIO_DURATION_S`` names its key."""
    if sc.duration is not None and sc.duration > MAX_SCENARIO_DURATION_S:
        raise ScenarioError(
            f"{source}: duration: {sc.duration:g} s is longer than the "
            f"{MAX_SCENARIO_DURATION_S:g} s a scenario may last"
        )
    for i, seg in enumerate(sc.robot.segments):
        seg_s = seg.twist()[0]
        if seg_s > MAX_SCENARIO_DURATION_S:
            raise ScenarioError(
                f"{source}: robot.segments[{i}] lasts {seg_s:.3g} s (its speed or rate is too small); "
                f"a scenario may last at most {MAX_SCENARIO_DURATION_S:g} s"
            )
    if sc.duration is None and sc.segment_end_s > MAX_SCENARIO_DURATION_S:
        raise ScenarioError(
            f"{source}: robot.segments last {sc.segment_end_s:.3g} s, longer than the "
            f"{MAX_SCENARIO_DURATION_S:g} s a scenario may last"
        )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{p}: cannot read: {exc}") from None
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ScenarioError(f"{p}{where}: invalid YAML: {problem}") from None
    return Scenario.from_dict(data, source=str(p))


def builtin_scenario(name: str) -> Path:
    """Path of a built-in scenario (``corridor``, ``loop``, ``smoke``, ``smoke_gyro``)."""
    stem = name[:-5] if name.endswith(".yaml") else name
    root = importlib.resources.files("radarslam.scenarios")
    res = root / f"{stem}.yaml"
    if not res.is_file():
        names = sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))
        raise ScenarioError(f"{name}: no such built-in scenario (available: {', '.join(names)})")
    return Path(str(res))


# ---- error formatting ------------------------------------------------------------------------


def _key_path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "<top level>"


def _one_line(source: str, exc: ValidationError) -> str:
    errors = exc.errors()
    err = errors[0]
    loc = tuple(err.get("loc", ()))
    kind = err.get("type", "")
    if kind == "extra_forbidden":
        problem = "unknown key"
        allowed = _allowed_keys(loc[:-1])
        if allowed:
            problem += f" (allowed: {', '.join(allowed)})"
    elif kind == "missing" and loc and isinstance(loc[-1], int):
        loc = loc[:-1]  # a short tuple, e.g. a point [x] instead of [x, y]
        problem = f"too few items (item {err['loc'][-1]} is missing)"
    elif kind == "missing":
        problem = "missing required key"
    else:
        problem = str(err.get("msg", "invalid value"))
        if problem.startswith("Value error, "):
            problem = problem[len("Value error, ") :]
        elif "input" in err and not isinstance(err["input"], (dict, list)):
            problem += f" (got {err['input']!r})"
    more = f" (+{len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    return f"{source}: {_key_path(loc)}: {problem}{more}"


def _allowed_keys(parent: tuple) -> list[str]:
    """Field names (aliases) of the section at ``parent``, for 'unknown key' messages."""
    model: Any = Scenario
    for part in parent:
        if isinstance(part, int):
            continue
        field = model.model_fields.get(part) or next((f for f in model.model_fields.values() if f.alias == part), None)
        if field is None:
            return []
        ann = field.annotation
        model = _inner_model(ann)
        if model is None:
            return []
    return [f.alias or n for n, f in model.model_fields.items()]


def _inner_model(ann: Any) -> Any:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for arg in getattr(ann, "__args__", ()) or ():
        m = _inner_model(arg)
        if m is not None:
            return m
    return None


def _check_radar_overrides(radar: Mapping[str, Any]) -> None:
    """Apply the overrides to the default config and type-check each field."""
    RadarConfig.default().with_overrides(radar)  # raises ValueError naming radar.<key>
    defaults = RadarConfig.default()
    for mode, fields in radar.items():
        if mode == "frame_period_s":
            if not isinstance(fields, (int, float)) or isinstance(fields, bool) or fields <= 0:
                raise ValueError(f"radar.frame_period_s: expected a positive number (got {fields!r})")
            continue
        for key, value in fields.items():
            ref = getattr(defaults.mode(mode), key)
            if isinstance(ref, tuple):
                ok = isinstance(value, (list, tuple)) and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
                )
            elif isinstance(ref, bool):
                ok = isinstance(value, bool)
            elif isinstance(ref, int):
                ok = isinstance(value, int) and not isinstance(value, bool) and value > 0
            else:
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not ok:
                raise ValueError(f"radar.{mode}.{key}: expected {type(ref).__name__} like {ref!r} (got {value!r})")

"""Validated run configuration (``cam-push simulate CONFIG.yaml --out DIR``).

Schema (YAML; every key optional, defaults are those of the dataclasses below)::

    name: exp                # str, non-empty
    support: double          # double | single_right
    horizon_s: 3.0           # > 0, simulated time (s)
    push:                    # cam_push.sim.push.PushParams (same field names)
      start_s: 1.0           # >= 0
      impulse_Ns: 18.0       # >= 0
      direction_deg: 0.0     # any finite number (0 = +x = push from behind, 90 = +y)
      duration_s: 0.1        # > 0
      height_offset_m: 0.0   # in [-0.3, 0.3], along world z from hip height
    controller:
      cam_enabled: false     # the CAM hip strategy of Sec. III (see docs/cam.md for its status)
      alpha: 0.9             # in [0, 1], eq. (23); a number (all axes) or {x: .., y: .., z: ..}
      beta: 0.4              # in (0, 1], eq. (27); same forms
      mu: 0.5                # in (0, 2], friction coefficient of the wrench distribution QP
      kp: 1.0                # in (0, 100], scaling of the posture gain K_p (eq. 16)
      ql: 1.0                # in (0, 100], scaling of the CAM task weight Q_l (eq. 13)
      qp: 1.0                # in (0, 100], scaling of the posture task weight Q_p (eq. 13)
      ka: 1.0                # in (0, 100], scaling of the limit-avoidance gain K_a (eq. 17)
    model:                   # the simulated robot vs the controller's nominal model
      mass_scale: 1.0        # in [0.5, 2], every body's mass and inertia (controller: nominal)
      friction: 1.0          # in (0, 2], sole-floor sliding friction (the controller assumes mu)
      push_height_offset_m: 0.0  # in [-0.3, 0.3], error of the push point's height, m (added
                                 # to push.height_offset_m)
    seed: 0                  # integer >= 0

Bad input raises ``ConfigError``, whose message is one line naming the dotted field, the bad value
and what is allowed, e.g. ``push.impulse_Ns: must be a number >= 0, got -3``. A push that ends
after ``horizon_s`` is such an error (``push.start_s``), and so is a key given twice anywhere
in the file (YAML would keep the last silently). Numbers may be written in exponent form,
``1e-3`` or ``5E2`` (YAML 1.2; PyYAML alone follows YAML 1.1 and reads them as text). A valid
setting that has no effect is a ``ConfigWarning``: ``alpha``, ``beta``, ``l_max``, ``kp``,
``ql``, ``qp``, ``ka`` away from their defaults while ``controller.cam_enabled`` is false (they
act through the CAM hip strategy only).

Every command that reads a config takes ``--set KEY=VALUE`` overrides (repeatable):
``cam-push region configs/region.yaml --set controller.l_max=8 --set name=region_bounded``
runs the config with those settings changed. ``KEY`` is dotted (``push.impulse_Ns.min``),
``VALUE`` is read as YAML (``apply_overrides``), and the result is checked as a file is, so a
bad key or value is the same one-line error, which then names the ``--set`` it came from.

The validation is declarative: each dataclass field carries a ``Spec`` (``Number``,
``Integer``, ``Boolean``, ``Choice``, ``Text``, ``PerAxis``, ``Section``) in its metadata, and
``parse_section`` walks a mapping against a dataclass. Later configurations (sweeps, regions,
tuning) add their own ``Spec`` kinds (e.g. leaves that are lists or ranges) on the same machinery.
"""

from __future__ import annotations

import abc
import dataclasses
import math
import os
import re
import warnings
from collections.abc import Mapping
from typing import Any, ClassVar

import yaml

__all__ = [
    "AXES",
    "Boolean",
    "Choice",
    "ConfigError",
    "ConfigWarning",
    "ControllerConfig",
    "Integer",
    "ModelConfig",
    "Number",
    "PerAxis",
    "PushConfig",
    "Section",
    "SimConfig",
    "Spec",
    "Text",
    "apply_overrides",
    "check_push_ends",
    "joint_share",
    "load_config",
    "load_yaml",
    "option",
    "override_source",
    "parse_override",
    "parse_section",
    "read_mapping",
    "section",
    "to_dict",
    "warn_cam_only",
]

AXES = ("x", "y", "z")


class ConfigError(Exception):
    """A configuration error; ``str(e)`` is one line: ``<dotted.field>: <what is wrong>``.

    Attributes:
        field: dotted path of the offending field ("" for file-level problems).
        message: what is wrong and what is allowed.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        # One line, whatever the message came from (e.g. multi-line YAML parser errors).
        self.message = " ".join(str(message).split())
        super().__init__(f"{field}: {self.message}" if field else self.message)


def _show(value: Any) -> str:
    """A value as the user wrote it, short and on one line (YAML spelling for bools/None)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null (nothing)"
    text = " ".join(repr(value).split())
    return text if len(text) <= 60 else text[:57] + "..."


def _kind(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    names = {bool: "a boolean", str: "a string", list: "a list", dict: "a mapping"}
    for t, n in names.items():
        if isinstance(value, t):
            return n
    return type(value).__name__


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


# --------------------------------------------------------------------------------------------
# Field specs


class Spec(abc.ABC):
    """How one configuration value is checked and converted.

    ``parse(value, path, default)`` returns the converted value or raises ``ConfigError`` with
    ``path`` (dotted). ``default`` is the field's default (some specs fill partial input).
    ``unavailable`` maps a valid value to a reason it cannot be used yet.
    """

    unavailable: ClassVar[Mapping[Any, str]] = {}

    @abc.abstractmethod
    def parse(self, value: Any, path: str, default: Any) -> Any:
        """The checked, converted value (raises ``ConfigError`` naming ``path``)."""

    @abc.abstractmethod
    def describe(self) -> str:
        """What is allowed, as it reads after 'must be'."""

    def fail(self, path: str, value: Any, hint: str = "") -> ConfigError:
        got = _show(value)
        if hint:
            got = f"{got} ({hint})"
        return ConfigError(path, f"must be {self.describe()}, got {got}")


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclasses.dataclass(frozen=True)
class Number(Spec):
    """A finite real number (int or float, never bool) in an optional interval; gives float."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def describe(self) -> str:
        return f"a number{self._range()}"

    def _range(self) -> str:
        if self.lo is not None and self.hi is not None:
            left = "(" if self.lo_open else "["
            right = ")" if self.hi_open else "]"
            return f" in {left}{_fmt(self.lo)}, {_fmt(self.hi)}{right}"
        if self.lo is not None:
            return f" {'>' if self.lo_open else '>='} {_fmt(self.lo)}"
        if self.hi is not None:
            return f" {'<' if self.hi_open else '<='} {_fmt(self.hi)}"
        return ""

    def _in_range(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def _check_type(self, value: Any, path: str) -> None:
        # bool is an int subclass in Python: `impulse_Ns: true` must not read as 1.
        if isinstance(value, bool) or not isinstance(value, int | float):
            hint = _kind(value)
            if isinstance(value, str):
                try:
                    float(value)
                    # A number in quotes (or given as a string through the Python API).
                    hint += "; write the number without quotes"
                except ValueError:
                    pass
            raise self.fail(path, value, hint)

    def parse(self, value: Any, path: str, default: Any) -> float:
        self._check_type(value, path)
        x = float(value)
        if not math.isfinite(x) or not self._in_range(x):
            raise self.fail(path, value)
        return x


@dataclasses.dataclass(frozen=True)
class Integer(Number):
    """An integer (never bool, never float) in an optional interval; gives int."""

    def describe(self) -> str:
        return f"an integer{self._range()}"

    def parse(self, value: Any, path: str, default: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(path, value, _kind(value) if not isinstance(value, float) else "")
        if not self._in_range(value):
            raise self.fail(path, value)
        return int(value)


@dataclasses.dataclass(frozen=True)
class Boolean(Spec):
    """true or false (YAML booleans only; 0/1 and strings are rejected)."""

    def describe(self) -> str:
        return "true or false"

    def parse(self, value: Any, path: str, default: Any) -> bool:
        if not isinstance(value, bool):
            raise self.fail(path, value)
        return value


@dataclasses.dataclass(frozen=True)
class Choice(Spec):
    """One of a fixed set of strings."""

    choices: tuple[str, ...] = ()

    def describe(self) -> str:
        return "one of " + " | ".join(self.choices)

    def parse(self, value: Any, path: str, default: Any) -> str:
        if not isinstance(value, str) or value not in self.choices:
            raise self.fail(path, value)
        return value


@dataclasses.dataclass(frozen=True)
class Text(Spec):
    """A non-empty string."""

    def describe(self) -> str:
        return "a non-empty string"

    def parse(self, value: Any, path: str, default: Any) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(path, value)
        return value


@dataclasses.dataclass(frozen=True)
class PerAxis(Spec):
    """A per-axis (x, y, z) value: one number for all axes, or a mapping {x:, y:, z:}.

    Gives a 3-tuple of floats. In the mapping form, missing axes keep the field's default.
    """

    inner: Number = Number()

    def describe(self) -> str:
        return f"{self.inner.describe()} or a mapping {{x: .., y: .., z: ..}} of such numbers"

    def parse(self, value: Any, path: str, default: Any) -> tuple[float, float, float]:
        if isinstance(value, Mapping):
            unknown = [k for k in value if k not in AXES]
            if unknown:
                raise ConfigError(
                    _join(path, str(unknown[0])), f"unknown key (allowed: {', '.join(AXES)})"
                )
            return tuple(
                self.inner.parse(value[a], _join(path, a), None) if a in value else float(d)
                for a, d in zip(AXES, default, strict=True)
            )
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(path, value, _kind(value))
        x = self.inner.parse(value, path, None)
        return (x, x, x)


@dataclasses.dataclass(frozen=True)
class Section(Spec):
    """A nested mapping described by a dataclass whose fields carry specs (see ``option``)."""

    cls: type = object

    def describe(self) -> str:
        return "a mapping"

    def parse(self, value: Any, path: str, default: Any) -> Any:
        return parse_section(self.cls, value, path)


def option(default: Any, spec: Spec, doc: str = "") -> Any:
    """A dataclass field with an immutable default and its ``Spec`` (and a one-line doc)."""
    return dataclasses.field(default=default, metadata={"spec": spec, "doc": doc})


def section(cls: type, doc: str = "") -> dict:
    """Field metadata of a nested section; use with ``dataclasses.field(default_factory=cls)``."""
    return {"spec": Section(cls), "doc": doc}


def parse_section(cls: type, value: Any, path: str = "") -> Any:
    """Build dataclass ``cls`` from mapping ``value``, checking every key against its spec.

    Unknown keys are errors (they are usually typos); missing keys take the dataclass defaults.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if value is None and path:
        value = {}  # `push:` with every entry commented out: all defaults
    if not isinstance(value, Mapping):
        what = "must be a mapping of settings" if path else "top level must be a mapping"
        raise ConfigError(path, f"{what}, got {_kind(value)}")
    for key in value:
        if key not in fields:
            raise ConfigError(_join(path, str(key)), f"unknown key (allowed: {', '.join(fields)})")
    kwargs = {}
    for name, f in fields.items():
        if name not in value:
            continue
        spec: Spec = f.metadata["spec"]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        sub = _join(path, name)
        kwargs[name] = spec.parse(value[name], sub, default)
    return cls(**kwargs)


# --------------------------------------------------------------------------------------------
# The simulate configuration


# Scalings of the motion optimization's diagonal gain and weight matrices (1 = hand-tuned default).
GAIN_SCALE = Number(lo=0.0, hi=100.0, lo_open=True)
# The CAM storage bound of the reference generator (cam_reference, "Storage bound"; not in the
# paper), per axis; 0 = no bound, the paper's generator.
STORAGE_BOUND = PerAxis(Number(lo=0.0, hi=100.0))
STORAGE_BOUND_DOC = "N m s, bound on |l_ref| per axis (not in the paper); 0: none"
# motion_opt.JointLimitShare of the top-level joint_rate_fraction / joint_range_fraction
# (static: a new value recompiles).
JOINT_SHARE = Number(lo=0.0, hi=1.0, lo_open=True)
JOINT_RATE_FRACTION_DOC = "share of the joint velocity limits eq. (17) lets the command use"
JOINT_RANGE_FRACTION_DOC = "share of the joint position ranges eq. (17) lets the command use"


def joint_share(cfg):
    """``motion_opt.JointLimitShare`` of a simulate, region or sweep config."""
    from cam_push.control.motion_opt import JointLimitShare

    return JointLimitShare(rate=cfg.joint_rate_fraction, range=cfg.joint_range_fraction)


# ``metrics.MARGINS`` (not imported: reading a config must not load JAX; tests/test_config.py
# checks that the two agree).
MARGINS = ("reserve", "capture", "criteria")
MARGIN_DOC = (
    "recovery margin: reserve (the capture point's distance to the CoP area's edge times the "
    "leg joints' torque reserve, and the fall criteria) | capture (the capture point's "
    "distance alone, and the fall criteria) | criteria (the fall criteria alone); metrics' "
    "docstring"
)


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """The push (``cam_push.sim.push``; the field names are those of ``PushParams``)."""

    start_s: float = option(1.0, Number(lo=0.0), "s, start time t0")
    impulse_Ns: float = option(18.0, Number(lo=0.0), "N s, impulse I")
    direction_deg: float = option(0.0, Number(), "deg, 0 = +x (from behind), 90 = +y")
    duration_s: float = option(0.1, Number(lo=0.0, lo_open=True), "s, half-sine duration T")
    height_offset_m: float = option(
        0.0, Number(lo=-0.3, hi=0.3), "m, along world z from hip height"
    )


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Controller parameters; ``alpha``/``beta`` per axis (x, y, z) of the virtual stance foot.

    alpha: eq. (23), tau_thres = alpha tau_min/max (hip strategy activation threshold).
    beta: eq. (27), ldot_max = beta max |ldot_ref| (speed of the CAM reduction phase).
    mu: Coulomb friction coefficient of the wrench distribution QP (Sec. II-B, after eq. (8)).
    l_max: the CAM storage bound of the reference generator (not in the paper; docs/cam.md).
    """

    cam_enabled: bool = option(False, Boolean(), "CAM-based hip strategy on/off")
    alpha: tuple[float, float, float] = option(
        (0.9, 0.9, 0.9), PerAxis(Number(lo=0.0, hi=1.0)), "eq. (23), per axis"
    )
    beta: tuple[float, float, float] = option(
        (0.4, 0.4, 0.4), PerAxis(Number(lo=0.0, hi=1.0, lo_open=True)), "eq. (27), per axis"
    )
    mu: float = option(0.5, Number(lo=0.0, hi=2.0, lo_open=True), "friction coefficient")
    kp: float = option(1.0, GAIN_SCALE, "scaling of K_p (eq. 16)")
    ql: float = option(1.0, GAIN_SCALE, "scaling of Q_l (eq. 13)")
    qp: float = option(1.0, GAIN_SCALE, "scaling of Q_p (eq. 13)")
    ka: float = option(1.0, GAIN_SCALE, "scaling of K_a (eq. 17)")
    l_max: tuple[float, float, float] = option((0.0, 0.0, 0.0), STORAGE_BOUND, STORAGE_BOUND_DOC)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The simulated robot's deviation from the controller's nominal model (robustness)."""

    mass_scale: float = option(1.0, Number(lo=0.5, hi=2.0), "body masses and inertias x this")
    friction: float = option(1.0, Number(lo=0.0, hi=2.0, lo_open=True), "sole-floor friction")
    push_height_offset_m: float = option(
        0.0, Number(lo=-0.3, hi=0.3), "m, push height error (added to push.height_offset_m)"
    )

    @property
    def nominal(self) -> bool:
        """True if this is the controller's own model (no plant variation needed)."""
        return self.mass_scale == 1.0 and self.friction == 1.0


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """One simulation run (``cam-push simulate``)."""

    name: str = option("exp", Text(), "run name")
    support: str = option("double", Choice(("double", "single_right")), "support phase")
    horizon_s: float = option(3.0, Number(lo=0.0, lo_open=True), "s, simulated time")
    joint_rate_fraction: float = option(1.0, JOINT_SHARE, JOINT_RATE_FRACTION_DOC)
    joint_range_fraction: float = option(1.0, JOINT_SHARE, JOINT_RANGE_FRACTION_DOC)
    push: PushConfig = dataclasses.field(
        default_factory=PushConfig, metadata=section(PushConfig, "the push")
    )
    controller: ControllerConfig = dataclasses.field(
        default_factory=ControllerConfig,
        metadata=section(ControllerConfig, "controller parameters"),
    )
    model: ModelConfig = dataclasses.field(
        default_factory=ModelConfig, metadata=section(ModelConfig, "model uncertainty")
    )
    margin: str = option("reserve", Choice(MARGINS), MARGIN_DOC)
    seed: int = option(0, Integer(lo=0), "random seed")


def _read_yaml(path: str | os.PathLike) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise ConfigError("", f"config file not found: {os.fspath(path)}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        raise ConfigError("", f"cannot read config file {os.fspath(path)}: {e}") from None
    return load_yaml(text, os.fspath(path))


class _ConfigLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: ``1e-3``, ``5E2`` and ``2e+3`` are numbers
    (YAML 1.1, which PyYAML follows, reads an exponent without a dot and a sign as text)."""


_ConfigLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _check_duplicates(node: yaml.Node, path: str = "") -> None:
    """Raise ``ConfigError`` at the first mapping that repeats a key (PyYAML keeps the last
    silently: two ``push:`` blocks would drop the first without a word)."""
    if isinstance(node, yaml.MappingNode):
        seen: dict[Any, int] = {}
        for k, v in node.value:
            if isinstance(k, yaml.ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                name = k.value
                sub = _join(path, name)
                if name in seen:
                    raise ConfigError(
                        sub,
                        f"duplicate key (first at line {seen[name]}, again at line "
                        f"{k.start_mark.line + 1}; give each key once)",
                    )
                seen[name] = k.start_mark.line + 1
                _check_duplicates(v, sub)
            else:
                _check_duplicates(v, path)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _check_duplicates(v, f"{path}[{i}]")


def load_yaml(text: str, where: str = "<config>") -> Any:
    """YAML ``text`` as data, read as a config is: YAML 1.2 floats (``1e-3``), and a repeated
    key anywhere is an error. Raises ``ConfigError`` (one line; ``where`` names the file)."""
    loader = _ConfigLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_duplicates(node)
        return loader.construct_document(node)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e)
        raise ConfigError("", f"{where}: YAML syntax error{at}: {problem}") from None
    finally:
        loader.dispose()


def read_mapping(source: str | os.PathLike | Mapping) -> Mapping:
    """The top-level mapping of a config given as a YAML file path or as a mapping.

    Raises:
        ConfigError: the file is missing or unreadable, its YAML is malformed, or the top level
            is not a mapping (one line).
    """
    if isinstance(source, Mapping):
        return source
    if not isinstance(source, str | os.PathLike):
        raise ConfigError("", f"top level must be a mapping, got {_kind(source)}")
    data = _read_yaml(source)
    if not isinstance(data, Mapping):
        got = "an empty file" if data is None else _kind(data)
        raise ConfigError("", f"{os.fspath(source)}: top level must be a mapping, got {got}")
    return data


def parse_override(text: str) -> tuple[str, Any]:
    """One ``--set`` override, ``KEY=VALUE``: the dotted ``KEY`` (``push.impulse_Ns``) and
    ``VALUE`` read as YAML, as a config file reads it (``load_yaml``: ``20`` is a number,
    ``true`` a boolean, ``[0, 180]`` a list, ``{min: 0, max: 64}`` a mapping).

    Raises:
        ConfigError: no ``=``, an empty key or key part, or a YAML syntax error in ``VALUE``
            (one line).
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part.strip() for part in key.split(".")):
        raise ConfigError(
            "--set",
            f"must be KEY=VALUE with a dotted KEY, e.g. push.impulse_Ns=20, got {_show(text)}",
        )
    key = ".".join(part.strip() for part in key.split("."))
    return key, load_yaml(raw, f"--set {key}")


def apply_overrides(source: str | os.PathLike | Mapping, overrides) -> dict:
    """The config ``source`` (a YAML file path or a mapping) with ``overrides`` set.

    ``overrides`` are ``KEY=VALUE`` strings (``parse_override``) or ``(KEY, value)`` pairs, in
    order (a key given twice takes the last value). A dotted key sets an entry of a nested
    mapping, creating the mappings it names where the config has none (``push.start_s=0.5``
    without a ``push:`` section); the loader then checks the result as it checks a file, so a
    misspelt key or a value out of range is the same one-line ``ConfigError``. ``source`` is
    not changed.

    Raises:
        ConfigError: a malformed override, or a key below a setting that is not a mapping
            (``push.impulse_Ns.min`` where ``impulse_Ns`` is a list), or the file problems of
            ``read_mapping``.
    """
    out = dict(read_mapping(source))
    for item in overrides:
        key, value = parse_override(item) if isinstance(item, str) else item
        parts = key.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            sub = node.get(part)
            if sub is None:
                sub = {}
            elif not isinstance(sub, Mapping):
                here = ".".join(parts[: i + 1])
                raise ConfigError(
                    here,
                    f"is {_show(sub)} in the config, not a mapping, so {key} cannot be set; "
                    f"set {here} itself (--set {here}=VALUE)",
                )
            node[part] = sub = dict(sub)  # a copy: source's mappings stay as they were
            node = sub
        node[parts[-1]] = value
    return out


def override_source(field: str, overrides) -> str | None:
    """The override among ``overrides`` (``KEY=VALUE`` strings) that set ``field`` (a dotted
    path, e.g. of a ``ConfigError``), an entry below it or a mapping above it; ``None`` if none
    did. With several, the last one."""
    found = None
    for text in overrides:
        key = ".".join(part.strip() for part in text.partition("=")[0].split("."))
        if field and (
            key == field or field.startswith((key + ".", key + "[")) or key.startswith(field + ".")
        ):
            found = text
    return found


def check_push_ends(start_s: float, duration_s: float, horizon_s: float, field: str) -> None:
    """A push must end within the simulated time (raises ``ConfigError`` naming ``field``)."""
    if start_s + duration_s > horizon_s:
        raise ConfigError(
            field,
            f"the push must end within horizon_s = {horizon_s:g} s, got start {start_s:g} s "
            f"+ duration {duration_s:g} s",
        )


def load_config(source: str | os.PathLike | Mapping) -> SimConfig:
    """Load and validate a simulate configuration from a YAML file path or a mapping.

    Raises:
        ConfigError: one line naming the field, the bad value and what is allowed (or the file
            problem: missing, unreadable, YAML syntax, top level not a mapping).
    """
    data = read_mapping(source)
    cfg = parse_section(SimConfig, data)
    check_push_ends(cfg.push.start_s, cfg.push.duration_s, cfg.horizon_s, "push.start_s")
    warn_cam_only(data.get("controller"), cfg.controller, [cfg.controller.cam_enabled])
    return cfg


class ConfigWarning(UserWarning):
    """A valid setting that has no effect (the command line prints it as one line)."""


# Controller keys that act through the CAM hip strategy only: with it off the reference
# generator still runs (its phases are recorded) but nothing it computes reaches the robot.
CAM_ONLY_KEYS = ("alpha", "beta", "l_max", "kp", "ql", "qp", "ka")


def _default(cls: type, name: str) -> Any:
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def warn_cam_only(raw: Any, parsed: Any, cam_values, path: str = "controller", same=None):
    """Warn (``ConfigWarning``) for each CAM-only key that the raw ``controller`` mapping
    ``raw`` sets away from its default when no value of ``cam_values`` (the resolved
    ``cam_enabled`` setting or grid) is true. ``parsed`` is the parsed section (a dataclass);
    ``same(value, default)`` compares a parsed value with the field's default (default ==).
    A value equal to the default changes nothing either way (a resolved config written back
    by ``to_dict`` holds every key), so it is not warned about.

    Returns the warnings' messages.
    """
    if any(cam_values) or not isinstance(raw, Mapping):
        return []
    same = same or (lambda a, b: a == b)
    msgs = [
        f"{_join(path, k)}: has no effect with {_join(path, 'cam_enabled')} false (it acts "
        "through the CAM hip strategy)"
        for k in CAM_ONLY_KEYS
        if k in raw and not same(getattr(parsed, k), _default(type(parsed), k))
    ]
    for m in msgs:
        warnings.warn(m, ConfigWarning, stacklevel=3)
    return msgs


def to_dict(cfg: Any) -> dict:
    """The resolved configuration as plain JSON-serializable data (accepted by ``load_config``).

    Per-axis values are written as {x: .., y: .., z: ..}.
    """
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(f.metadata.get("spec"), PerAxis):
            out[f.name] = dict(zip(AXES, v, strict=True))
        else:
            out[f.name] = v
    return out

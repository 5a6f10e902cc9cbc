"""What every configuration dataclass shares: typed fields, dict and YAML I/O, one override grammar.

A config is a frozen dataclass deriving :class:`ConfigBase`. At construction every field is
checked against its annotation (ints are ints, never bools; floats also accept ints and numeric
strings such as YAML 1.1's ``"3e-4"``; tuples accept lists; a nested config accepts a mapping of
its fields), then the class's :meth:`ConfigBase.validate` checks values. Errors are
:class:`ConfigError` naming ``Class.field``, the value and what is allowed.

Overrides (:func:`load_config`, the CLI) are ``section.key=value`` with the value read as YAML;
a bare ``key=value`` is accepted where exactly one field of the config or its sections has that
name.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import yaml

from iamappo.common.errors import ConfigError

C = TypeVar("C", bound="ConfigBase")

_FLOAT = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")


SEED_MAX = 2**32 - 1
"""The largest seed a config takes: numpy's generators take [0, 2**32); the seeds derived from
one (seed + 2, 12345 + seed) stay far inside torch's 64-bit range."""


def is_int(x: Any) -> bool:
    """An int that is not a bool (``True`` is an int to Python, not a count to a config)."""
    return isinstance(x, int) and not isinstance(x, bool)


def is_number(x: Any) -> bool:
    """An int or float that is not a bool."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


class ConfigBase:
    """Mixin for frozen dataclass configs: typed fields, plain-dict round trip, unknown keys
    refused. Subclasses put their value checks in :meth:`validate`."""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            where = f"{type(self).__name__}.{f.name}"
            value = _coerce(getattr(self, f.name), hints[f.name], where)
            object.__setattr__(self, f.name, value)
        self.validate()

    def validate(self) -> None:
        """Check values beyond their types; raise :class:`ConfigError` via :meth:`need`."""

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dicts, lists and scalars, suitable for YAML and JSON."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
        """Build from a mapping; unknown keys are an error that lists the valid ones.

        A nested config given as a partial mapping overrides that field's default, not its
        class's defaults (fine-tuning's MAPPO defaults differ from a teacher's).
        """
        if not isinstance(data, Mapping):
            raise ConfigError(f"{cls.__name__}: expected a mapping of fields, got {data!r}")
        known = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(
                f"unknown {cls.__name__} field(s) {unknown}; valid fields are: {sorted(known)}"
            )
        sections = _sections(cls)
        values = dict(data)
        for name, kind in sections.items():
            if isinstance(values.get(name), Mapping):
                base = _default(known[name])
                merged = {**(base.to_dict() if base is not None else {}), **values[name]}
                values[name] = kind.from_dict(merged)
        return cls(**values)

    def replace(self: C, **changes: Any) -> C:
        """A copy with some fields changed (a nested mapping changes some of a section's
        fields), validated again."""
        current = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        for name, value in changes.items():
            if isinstance(value, Mapping) and isinstance(current.get(name), ConfigBase):
                changes[name] = current[name].replace(**value)
        unknown = sorted(set(changes) - set(current))
        if unknown:
            raise ConfigError(
                f"unknown {type(self).__name__} field(s) {unknown}; valid fields are: "
                f"{sorted(current)}"
            )
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def need(self, ok: bool, field: str, allowed: str) -> None:
        """Unless ``ok``, raise ``ConfigError`` naming ``field``, its value and what is allowed."""
        if not ok:
            raise ConfigError(f"{type(self).__name__}.{field}={getattr(self, field)!r}: {allowed}")

    def need_seed(self, name: str = "seed") -> None:
        """The named field is a seed in 0..:data:`SEED_MAX`."""
        self.need(0 <= getattr(self, name) <= SEED_MAX, name, f"must be in 0..{SEED_MAX}")

    def need_finite(self, *names: str) -> None:
        """Every named float field is finite."""
        for name in names:
            self.need(math.isfinite(getattr(self, name)), name, "must be finite")

    def to_yaml(self, path: str | Path) -> None:
        """Write the config as YAML."""
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def from_yaml(cls: type[C], path: str | Path) -> C:
        """Read a config from a YAML file of its fields."""
        return cls.from_dict(read_yaml_mapping(path, cls.__name__))


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _sections(cls: type) -> dict[str, type[ConfigBase]]:
    """Fields of ``cls`` that are configs themselves, by name."""
    return {
        name: hint
        for name, hint in _hints(cls).items()
        if isinstance(hint, type) and issubclass(hint, ConfigBase)
    }


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _plain(x: Any) -> Any:
    if isinstance(x, ConfigBase):
        return x.to_dict()
    return [_plain(e) for e in x] if isinstance(x, tuple) else x


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """``value`` as the annotated type ``hint``, or ConfigError naming ``where``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, option, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}={value!r}: {errors}")
    if isinstance(hint, type) and issubclass(hint, ConfigBase):
        if isinstance(value, hint):
            return value
        if isinstance(value, Mapping):
            return hint.from_dict(value)
        raise ConfigError(f"{where}={value!r}: expected a mapping of {hint.__name__} fields")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}={value!r}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}={value!r}: expected a list of {len(args)} entries")
        return tuple(
            _coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}={value!r}: expected true or false")
    if hint is int:
        if is_int(value):
            return value
        raise ConfigError(f"{where}={value!r}: expected an integer")
    if hint is float:
        if is_number(value):
            return float(value) if isinstance(value, int) else value
        if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
            return float(value)
        raise ConfigError(f"{where}={value!r}: expected a number")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}={value!r}: expected a string")
    return value


# ---- files and overrides ----
def read_yaml_mapping(path: str | Path, what: str) -> dict[str, Any]:
    """A YAML file's top-level mapping (empty file: ``{}``); ConfigError naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ConfigError(
            f"{path}: no such config file; give a YAML file of {what} fields"
        ) from err
    except IsADirectoryError as err:
        raise ConfigError(f"{path} is a directory; give a YAML file of {what} fields") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path} is not a text file; give a YAML file of {what} fields") from err
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{path} is not valid YAML ({err})") from err
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of {what} fields, got {type(data).__name__}")
    return dict(data)


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> ``{key: value}``, each value read as YAML (numbers, lists,
    ``.inf``); keys are kept as written (``section.key`` or a bare ``key``)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ConfigError(
                f"override {pair!r}: expected section.key=value, e.g. mappo.total_env_steps=200000"
            )
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ConfigError(f"override {pair!r}: the value is not valid YAML ({err})") from err
        # YAML 1.1 reads 3e-4 (no dot) as a string; YAML 1.2 and every user read a number
        out[key] = float(value) if isinstance(value, str) and _FLOAT.fullmatch(value) else value
    return out


def apply_overrides(
    cls: type[ConfigBase], data: dict[str, Any], overrides: Mapping[str, Any]
) -> dict[str, Any]:
    """``data`` (a dict of ``cls`` fields) with ``overrides`` set, each at the path its key
    names: ``section.key`` (dots nest), or a bare key that is a field of ``cls`` or of exactly
    one of its sections."""
    data = dict(data)
    for key, value in overrides.items():
        path = _resolve(cls, key)
        node = data
        for part in path[:-1]:
            node[part] = dict(node.get(part) or {})
            node = node[part]
        node[path[-1]] = value
    return data


def _resolve(cls: type[ConfigBase], key: str) -> list[str]:
    parts = key.split(".")
    if len(parts) == 1:
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        if key in names and key not in _sections(cls):
            return [key]
        owners = [s for s, kind in _sections(cls).items() if key in _field_names(kind)]
        if len(owners) == 1:
            return [owners[0], key]
        if len(owners) > 1:
            options = ", ".join(f"{s}.{key}" for s in owners)
            raise ConfigError(f"override {key!r} is ambiguous: write one of {options}")
        raise ConfigError(f"override {key!r}: {cls.__name__} has no field {key!r}; {_valid(cls)}")
    kind: type[ConfigBase] = cls
    for part in parts[:-1]:
        sections = _sections(kind)
        if part not in sections:
            raise ConfigError(
                f"override {key!r}: {kind.__name__} has no section {part!r}; {_valid(cls)}"
            )
        kind = sections[part]
    if parts[-1] not in _field_names(kind):
        raise ConfigError(
            f"override {key!r}: {kind.__name__} has no field {parts[-1]!r}; valid fields are "
            f"{sorted(_field_names(kind))}"
        )
    return parts


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]


def _valid(cls: type[ConfigBase]) -> str:
    plain = sorted(_field_names(cls) - set(_sections(cls)))
    sections = [f"{s}.*" for s in _sections(cls)]
    return f"valid keys are {plain + sections}"


def load_config(
    cls: type[C], path: str | Path | None = None, overrides: Sequence[str] | Mapping[str, Any] = ()
) -> C:
    """``cls`` from an optional YAML file of its fields, then ``section.key=value`` overrides
    (strings, or a mapping already parsed). The one loader of the CLI and the pipeline."""
    data = read_yaml_mapping(path, cls.__name__) if path else {}
    parsed = overrides if isinstance(overrides, Mapping) else parse_overrides(overrides)
    return cls.from_dict(apply_overrides(cls, data, parsed))

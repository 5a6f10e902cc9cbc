"""What every configuration dataclass of the package shares: dict I/O and field-naming errors."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

C = TypeVar("C", bound="ConfigBase")


def is_int(x: Any) -> bool:
    """An int that is not a bool (``True`` is an int to Python, not a count to a config)."""
    return isinstance(x, int) and not isinstance(x, bool)


class ConfigError(ValueError):
    """A configuration value is impossible; the message names the field and what is allowed."""


class ConfigBase:
    """Mixin for frozen dataclass configs: plain-dict round trip, unknown keys refused."""

    def to_dict(self) -> dict[str, Any]:
        """Plain nested lists and scalars, suitable for YAML and JSON."""

        def plain(x: Any) -> Any:
            return [plain(e) for e in x] if isinstance(x, tuple) else x

        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
        """Build from a mapping; unknown keys are an error that lists the valid ones."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(
                f"unknown {cls.__name__} field(s) {unknown}; valid fields are: {sorted(known)}"
            )
        return cls(**data)

    def replace(self: C, **changes: Any) -> C:
        """A copy with some fields changed, validated again."""
        return self.from_dict({**self.to_dict(), **changes})

    def need(self, ok: bool, field: str, allowed: str) -> None:
        """Unless ``ok``, raise ``ConfigError`` naming ``field``, its value and what is allowed."""
        if not ok:
            raise ConfigError(f"{type(self).__name__}.{field}={getattr(self, field)!r}: {allowed}")

"""The registration settings: one typed object that ``deploy.yaml``, the commands and Python callers build.

:class:`RegistrationSettings` holds what a :class:`~dinoreg_edge.runtime.pipeline.Registrar` and a
stream need (threads, point budget, refine / acceptance / tracking / fallback modes, model scale, arena).
``deploy.yaml``'s ``runtime:`` section is this object plus the stream's budgets
(:class:`app.deploy_config.RuntimeConfig` extends it), and every command builds it through
:func:`cli.options` helpers, so a default or a check lives in one place (docs/design.md, "Settings").

Modes are enums and every mode that switches a step off is spelled ``off``. The older spelling
``none`` (``--refine none``, ``refine: none``) and YAML's unquoted ``off`` (read as ``false``) still
work; the first warns once that it is deprecated.
"""

from __future__ import annotations

import enum
import warnings
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_core import PydanticCustomError

from dinoreg_edge.core.threads import bounded_threads
from dinoreg_edge.errors import ConfigError
from dinoreg_edge.runtime.model_scale import ModelScaleRule


class _Mode(str, enum.Enum):
    """A mode whose str() and format() are its value ('off', not 'RefineMode.OFF'), as in messages and JSON."""

    def __str__(self) -> str:
        return str(self.value)

    def __format__(self, spec: str) -> str:
        return format(str(self.value), spec)


class RefineMode(_Mode):
    """After LGR: point-to-plane ICP kept only when the learned correspondences verify it, or nothing."""

    ICP = "icp"
    OFF = "off"


class AcceptanceMode(_Mode):
    """The bundle's calibrated acceptance rule (``failed`` for estimates it does not trust): all of it
    (its pose verifier decides RGB-D pairs, its view rule keeps what the verifier refused where the
    correspondences are rigid), its thresholds alone (the view rule: lets more mirror-like places
    through; docs/acceptance.md), or none."""

    BUNDLE = "bundle"
    VIEW_RULE = "view-rule"
    OFF = "off"


class TrackingMode(_Mode):
    """In a stream: verify each frame's predicted motion by ICP before the model runs, or always the model."""

    ICP = "icp"
    OFF = "off"


class FallbackMode(_Mode):
    """When the learned estimate is refused: a classical second opinion (FPFH + RANSAC on the dense
    clouds, refined by ICP, judged by the dense view check), or nothing."""

    CLASSICAL = "classical"
    OFF = "off"


MODE_ENUMS: dict[str, type[enum.Enum]] = {
    "refine": RefineMode,
    "acceptance": AcceptanceMode,
    "tracking": TrackingMode,
    "fallback": FallbackMode,
}
# older spellings of "off", accepted with a deprecation warning
DEPRECATED_OFF = ("none",)


def parse_mode(kind: str, value: Any) -> Any:
    """``value`` as the ``kind`` ('refine', 'acceptance', 'tracking') enum member.

    Accepts a member, its value, ``False`` (YAML 1.1 reads an unquoted ``off`` as false) and the
    deprecated ``none`` (warns). Raises :class:`ConfigError` naming the setting and the choices.
    """
    try:
        return _mode_member(kind, value)
    except ValueError as exc:
        raise ConfigError(f"{kind}: {exc}") from None


def _mode_member(kind: str, value: Any) -> Any:
    enum_type = MODE_ENUMS[kind]
    if isinstance(value, enum_type):
        return value
    if value is False:
        return enum_type("off")
    text = value.strip().lower() if isinstance(value, str) else value
    if text in DEPRECATED_OFF:
        warnings.warn(f"{kind} {value!r} is deprecated: write 'off'", FutureWarning, stacklevel=2)
        return enum_type("off")
    try:
        return enum_type(text)
    except ValueError:
        choices = ", ".join(m.value for m in enum_type)
        raise ValueError(f"expected one of {choices}, got {value!r}") from None


class RegistrationSettings(BaseModel):
    """What a registrar runs with. Frozen: derive another with :meth:`replace`.

    Attributes:
        threads: the CPU thread budget (ONNX Runtime intra-op threads, KD-tree query workers, the
            pair's two preparation workers); more than the CPUs warns and is the CPU count.
        max_points: cap on a frame's voxelised cloud (a seeded random subset), or None.
        refine: what runs after LGR (:class:`RefineMode`).
        acceptance: whether the bundle's acceptance rule turns untrusted estimates into ``failed``.
        tracking: whether a stream verifies predicted motion by ICP before running the model.
        fallback: what runs when the learned estimate is refused (:class:`FallbackMode`).
        model_scale: the network's unit of length: 'auto' (per pair) or a number >= 1
            (:mod:`runtime.model_scale`).
        bounded_memory: no ONNX Runtime memory arena (long-running streams: memory must not grow).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # strict: an int, never a bool (YAML's ``threads: true`` would otherwise be read as 1) nor "2"
    threads: int = Field(2, ge=1, strict=True)
    max_points: int | None = Field(30000, ge=100, strict=True)
    refine: RefineMode = RefineMode.ICP
    acceptance: AcceptanceMode = AcceptanceMode.BUNDLE
    tracking: TrackingMode = TrackingMode.ICP
    fallback: FallbackMode = FallbackMode.CLASSICAL  # a refused learned answer gets the classical second opinion
    model_scale: str | float = "auto"
    bounded_memory: bool = False

    @field_validator("threads")
    @classmethod
    def _threads(cls, value: int) -> int:
        return bounded_threads(value, "threads")

    @field_validator("refine", "acceptance", "tracking", "fallback", mode="before")
    @classmethod
    def _mode(cls, value: Any, info: Any) -> Any:
        try:
            return _mode_member(info.field_name, value)
        except ValueError as exc:
            raise PydanticCustomError("mode", "{reason}", {"reason": str(exc)}) from None

    @field_validator("model_scale", mode="before")
    @classmethod
    def _scale(cls, value: Any) -> str | float:
        try:
            rule = ModelScaleRule.parse(value)
        except ConfigError as exc:
            raise PydanticCustomError("model_scale", "{reason}", {"reason": str(exc)}) from None
        return "auto" if rule.fixed is None else rule.fixed

    @property
    def scale_rule(self) -> ModelScaleRule:
        """The model scale as a :class:`ModelScaleRule`."""
        return ModelScaleRule.parse(self.model_scale)

    def replace(self, **changes: Any) -> RegistrationSettings:
        """A copy with ``changes`` (validated like the constructor's arguments)."""
        return type(self).build(**{**{name: getattr(self, name) for name in type(self).model_fields}, **changes})

    def registration_fields(self) -> dict[str, Any]:
        """This object's :class:`RegistrationSettings` fields (a subclass's extra fields left out)."""
        return {name: getattr(self, name) for name in RegistrationSettings.model_fields}

    def registration(self) -> RegistrationSettings:
        """The registration part of a larger settings object (``deploy.yaml``'s runtime section)."""
        return RegistrationSettings(**self.registration_fields())

    @classmethod
    def build(cls, **values: Any) -> RegistrationSettings:
        """Validated settings from keyword values; a bad one is a :class:`ConfigError` naming the field."""
        from pydantic import ValidationError

        try:
            return cls(**values)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "settings"
            raise ConfigError(f"{where}: {first['msg']}") from None

    def to_json(self) -> dict[str, Any]:
        """The settings as plain JSON values (modes as their strings)."""
        return self.model_dump(mode="json")

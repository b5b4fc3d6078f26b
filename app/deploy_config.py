"""``deploy.yaml``: the deployment (bundle, frame source, calibration, runtime budget, keyframing,
outputs), validated with pydantic so an error names the field.

Relative paths are relative to the YAML file's folder. Read with PyYAML's safe loader only, within
the bounds of :mod:`core.documents` (size, depth, aliases, duplicate keys).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from dinoreg_edge.core.documents import load_yaml
from dinoreg_edge.devices.registry import UnknownSourceError, get_source_type
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.settings import RegistrationSettings


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SourceConfig(_Strict):
    type: str  # a registered source type (devices/registry.py)
    path: Path | None = None  # replay folder (replay types)
    options: dict[str, Any] = Field(default_factory=dict)  # passed to the source's constructor

    @field_validator("type")
    @classmethod
    def _registered(cls, v: str) -> str:
        try:
            get_source_type(v)
        except UnknownSourceError as exc:
            raise PydanticCustomError("unknown_source_type", "{reason}", {"reason": str(exc)}) from None
        return v


class RuntimeConfig(RegistrationSettings):
    """``runtime:``: the registration settings (threads, max_points, refine, acceptance, tracking,
    model_scale; :class:`~dinoreg_edge.runtime.settings.RegistrationSettings`, one definition of their
    defaults and checks) plus the stream's budgets. ``bounded_memory`` is on: a stream must not grow."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    latency_budget_ms: float = Field(1000.0, gt=0)  # per frame, end to end
    stage_budgets_ms: dict[str, float] = Field(default_factory=dict)
    keep_latest_only: Literal["auto", "always", "never"] = "auto"  # auto: for live or real-time sources
    bounded_memory: bool = True  # no ONNX Runtime arena


class KeyframeConfig(_Strict):
    # strict ints, as runtime.threads: YAML's ``true`` is not a count
    min_inliers: int = Field(30, ge=3, strict=True)  # fewer inliers against the keyframe -> new keyframe
    min_confidence: float = Field(0.05, ge=0, le=1)  # inlier ratio (an overlap proxy)
    max_interval: int = Field(30, ge=1, strict=True)  # frames after which a new keyframe is taken anyway
    min_tracked_overlap: float = Field(0.7, gt=0, le=1)  # a tracked frame overlapping the keyframe less -> new keyframe


RECORDING_DIR = "recording"  # outputs.dir / this: the recording (outputs.record)


class OutputsConfig(_Strict):
    dir: Path = Path("out/run")
    trajectory: str = "trajectory.txt"
    frames: str = "frames.jsonl"
    summary: str = "summary.json"
    record: bool = False  # also record the stream as a 3DMatch scan folder

    @field_validator("trajectory", "frames", "summary")
    @classmethod
    def _inside_dir(cls, v: str) -> str:
        # outputs.dir is the run's one output folder: a file outside it would be written where no
        # --overwrite guards it (a later run with another dir would silently replace it)
        name = os.path.normpath(v)
        if os.path.isabs(v) or name == os.pardir or name.startswith(os.pardir + os.sep):
            raise ValueError(
                f"{v!r} leaves outputs.dir; expected a file name inside outputs.dir (relative, no '..' out)"
            )
        return v

    @field_validator("trajectory", "frames", "summary")
    @classmethod
    def _distinct_files(cls, v: str, info: ValidationInfo) -> str:
        # Two outputs on one file would interleave (trajectory lines inside frames.jsonl) or overwrite.
        if not v.strip():
            raise ValueError("must name a file in outputs.dir")
        for other in ("trajectory", "frames"):
            if other != info.field_name and other in info.data and _same_name(info.data[other], v):
                raise ValueError(f"names the same file as outputs.{other} ({v!r}); each output needs its own file")
        if _same_name(v, RECORDING_DIR):
            raise ValueError(f"{v!r} is the recording folder's name (outputs.record); choose another file name")
        return v


def _same_name(a: str, b: str) -> bool:
    """Whether two output names relative to outputs.dir are one file (``./x`` and ``x`` are)."""
    return os.path.normcase(os.path.normpath(a)) == os.path.normcase(os.path.normpath(b))


class DeployConfig(_Strict):
    bundle: str  # bundle folder, or "untrained:<preset>" (see run.resolve_bundle)
    source: SourceConfig
    calibration: Path | None = None  # overrides the source's own calibration
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    keyframe: KeyframeConfig = Field(default_factory=KeyframeConfig)
    outputs: OutputsConfig = Field(default_factory=OutputsConfig)
    base_dir: Path = Path(".")  # set by load_deploy_config: the YAML file's folder

    @field_validator("bundle")
    @classmethod
    def _bundle_nonempty(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("must name a bundle folder")
        return v

    def resolve(self, p: Path | str) -> Path:
        p = Path(p)
        return p if p.is_absolute() else (self.base_dir / p)


def load_deploy_config(path: str | Path) -> DeployConfig:
    """Parse and validate a deploy.yaml; errors name the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"deploy config not found: {path}")
    raw = load_yaml(path)  # a DocumentError (an InputError) names the file and what is wrong
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected a mapping at the top level")
    try:
        config = DeployConfig.model_validate({**raw, "base_dir": path.resolve().parent})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(f"{path}: field '{where}': {first['msg']}") from None
    return config

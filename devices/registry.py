"""The frame-source registry: every source type ``deploy.yaml`` can name, with its facts.

One :class:`SourceType` per type: its name, a factory imported only when the source is built (so
``oak``'s depthai is imported only by a deployment that uses an OAK), whether it is live (processing
that falls behind drops stale frames), whether it reads a recording folder (``source.path``), whether
its frames carry colour images and their own camera calibration, and a one-line description.
Replay types also declare the replay formats they read (the names
:func:`dinoreg_edge.devices.replay.detect_format` returns and ``open_source``'s ``format:`` prefixes).
Each type names its typed ``source.options`` model (a :class:`~dinoreg_edge.devices.base.SourceOptions`
beside its factory); :meth:`SourceType.check_options` validates ``deploy.yaml``'s options with it.

Adding a source is one new module plus one line in :data:`SOURCES`.
"""

from __future__ import annotations

import importlib
import inspect
import reprlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pydantic import ValidationError

from dinoreg_edge.errors import InputError


class UnknownSourceError(InputError):
    """A source type (or replay format) that is not registered; the message lists the registered ones."""


@dataclass(frozen=True)
class SourceType:
    name: str
    factory: str  # "module:attribute" of the FrameSource class (or function), imported on first use
    description: str
    live: bool = False  # a live device: stale frames are dropped when processing falls behind
    needs_path: bool = False  # reads a recording folder: built as factory(path, **options)
    # replay formats this reader reads -> the keyword arguments that select the format
    # (default for a path source: one format under its own name, no arguments)
    formats: Mapping[str, Mapping[str, Any]] | None = None
    aliases: Mapping[str, str] = field(default_factory=dict)  # extra replay prefix -> one of its formats
    color: bool = True  # frames carry a colour image (a bundle with a visual branch needs one)
    camera: bool = True  # frames carry their camera calibration (otherwise deploy.yaml must give one)
    # the factory keyword that takes a calibration (a file or a Camera): deploy.yaml's `calibration:`
    # is passed through it, so a recording without its own intrinsics opens with the given ones
    camera_option: str | None = None
    # "module:attribute" of the SourceOptions model of the options deploy.yaml may give
    options: str = field(kw_only=True)

    def load(self) -> Callable[..., Any]:
        """The factory (imports its module now)."""
        return _import(self.factory)

    def options_model(self) -> Any:
        """The :class:`~dinoreg_edge.devices.base.SourceOptions` subclass of this type (imports its module now)."""
        return _import(self.options)

    def create(self, path: str | Path | None = None, /, **options: Any) -> Any:
        """An unopened source: ``factory(path, **options)`` for a path source, ``factory(**options)`` otherwise."""
        factory = self.load()
        return factory(path, **options) if self.needs_path else factory(**options)

    def option_names(self) -> tuple[str, ...] | None:
        """The keyword arguments the factory takes (its options model names only these), or None when it takes any.

        A class's ``__init__`` that forwards ``**kw`` to its base (the replay readers to
        :class:`ReplaySource`) takes the base's keywords too, so the walk follows the MRO while the
        signature ends in ``**kw``. A path source's first positional parameter is the path, not an option.
        """
        factory = self.load()
        if isinstance(factory, type):
            inits = [vars(c)["__init__"] for c in inspect.getmro(factory) if "__init__" in vars(c)]
            levels = [list(inspect.signature(f).parameters.values())[1:] for f in inits]  # [1:]: self
        else:
            levels = [list(inspect.signature(factory).parameters.values())]
        names: list[str] = []
        named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        for depth, params in enumerate(levels):
            if depth == 0 and self.needs_path:
                positional = [p for p in params if p.kind in (inspect.Parameter.POSITIONAL_ONLY, named[0])]
                params = [p for p in params if not positional or p is not positional[0]]
            names += [p.name for p in params if p.kind in named and p.name not in names]
            if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
                return tuple(names)
        return None

    def check_options(self, options: Mapping[str, Any], where: str = "source.options") -> dict[str, Any]:
        """The options given, validated by :meth:`options_model` (typed; only the keys given, so the
        factory's defaults apply to the rest).

        Raises:
            InputError naming ``<where>.<key>`` and what was expected (for an unknown key: the accepted ones).
        """
        model = self.options_model()
        try:
            parsed = model.model_validate(dict(options))
        except ValidationError as exc:
            error = exc.errors()[0]
            key = ".".join(str(p) for p in error["loc"])
            if error["type"] == "extra_forbidden":
                accepted = ", ".join(model.model_fields)
                raise InputError(
                    f"{where}.{key}: not an option of source type '{self.name}'; accepted: {accepted}"
                ) from None
            message = error["msg"].replace("Input should be ", "expected ", 1).replace("Value error, ", "", 1)
            raise InputError(f"{where}.{key}: {message}, got {reprlib.repr(error['input'])}") from None
        return {name: getattr(parsed, name) for name in parsed.model_fields_set}

    def replay_formats(self) -> Mapping[str, Mapping[str, Any]]:
        if self.formats is not None:
            return self.formats
        return {self.name: {}} if self.needs_path else {}


_REPLAY = "dinoreg_edge.devices.replay"

SOURCES: Mapping[str, SourceType] = MappingProxyType(
    {
        s.name: s
        for s in (
            SourceType(
                "synthetic",
                "dinoreg_edge.devices.synthetic:SyntheticSource",
                "ray-cast textured rooms with exact depth and ground-truth poses",
                options="dinoreg_edge.devices.synthetic.source:SyntheticOptions",
            ),
            SourceType(
                "3dmatch",
                f"{_REPLAY}.threedmatch:ThreeDMatchSource",
                "replay of a 3DMatch / 7-Scenes scan folder (also the recorder's output)",
                options=f"{_REPLAY}._base:RgbdFolderOptions",
                needs_path=True,
                aliases={"7scenes": "3dmatch"},
                camera_option="camera",
            ),
            SourceType(
                "tum",
                f"{_REPLAY}.tum:TUMSource",
                "replay of a TUM RGB-D sequence (rgb.txt + depth.txt)",
                options=f"{_REPLAY}.tum:TUMOptions",
                needs_path=True,
                camera_option="K",
            ),
            SourceType(
                "kitti",
                f"{_REPLAY}.kitti:KittiSource",
                "replay of KITTI camera + Velodyne (object split, or odometry with split=odometry)",
                options=f"{_REPLAY}.kitti:KittiOptions",
                needs_path=True,
                formats={"kitti-object": {"split": "object"}, "kitti-odometry": {"split": "odometry"}},
                aliases={"kitti": "kitti-object"},
            ),
            SourceType(
                "redwood",
                f"{_REPLAY}.redwood:RedwoodSource",
                "replay of a Redwood / Open3D RGB-D folder",
                options=f"{_REPLAY}._base:RgbdFolderOptions",
                needs_path=True,
                camera_option="camera",
            ),
            SourceType(
                "oak",
                "dinoreg_edge.devices.oak:OakSource",
                "live Luxonis OAK stereo RGB-D camera (depthai v3)",
                options="dinoreg_edge.devices.oak:OakOptions",
                live=True,
            ),
            SourceType(
                "realsense",
                "dinoreg_edge.devices.realsense:RealSenseSource",
                "live Intel RealSense RGB-D camera",
                options="dinoreg_edge.devices.realsense:RealSenseOptions",
                live=True,
            ),
            SourceType(
                "serial_lidar",
                "dinoreg_edge.devices.lidar:SerialLidarSource",
                "live serial LiDAR (LD06 / LD19, Unitree L2) with a camera",
                options="dinoreg_edge.devices.lidar.source:SerialLidarOptions",
                live=True,
                color=False,
                camera=False,
            ),
        )
    }
)


def _import(target: str) -> Any:
    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


def source_names() -> tuple[str, ...]:
    """The registered source types, in registry order."""
    return tuple(SOURCES)


def get_source_type(name: str) -> SourceType:
    """The registered source type ``name``; :class:`UnknownSourceError` listing the registered ones."""
    try:
        return SOURCES[name]
    except (KeyError, TypeError):
        raise UnknownSourceError(f"unknown source type {name!r}; registered: {', '.join(SOURCES)}") from None


def replay_formats() -> dict[str, tuple[SourceType, Mapping[str, Any]]]:
    """Every replay format, in registry order: format -> (the source type reading it, its keyword arguments)."""
    return {fmt: (s, kwargs) for s in SOURCES.values() for fmt, kwargs in s.replay_formats().items()}


def replay_prefixes() -> dict[str, str]:
    """Every ``format:`` prefix ``open_source`` accepts (formats and aliases) -> its replay format."""
    prefixes = {fmt: fmt for fmt in replay_formats()}
    for s in SOURCES.values():
        prefixes.update(s.aliases)
    return prefixes

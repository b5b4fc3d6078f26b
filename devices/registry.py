"""The frame-source registry: every source type ``deploy.yaml`` can name, with its facts.

One :class:`SourceType` per type: its name, a factory imported only when the source is built (so
``oak``'s depthai is imported only by a deployment that uses an OAK), whether it is live (processing
that falls behind drops stale frames), whether it reads a recording folder (``source.path``), whether
its frames carry colour images and their own camera calibration, and a one-line description.
Replay types also declare the replay formats they read (the names
:func:`dinoreg_edge.devices.replay.detect_format` returns and ``open_source``'s ``format:`` prefixes).
:meth:`SourceType.check_options` checks ``source.options`` against the factory's signature.

Adding a source is one new module plus one line in :data:`SOURCES`.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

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

    def load(self) -> Callable[..., Any]:
        """The factory (imports its module now)."""
        module, _, attribute = self.factory.partition(":")
        return getattr(importlib.import_module(module), attribute)

    def create(self, path: str | Path | None = None, /, **options: Any) -> Any:
        """An unopened source: ``factory(path, **options)`` for a path source, ``factory(**options)`` otherwise."""
        factory = self.load()
        return factory(path, **options) if self.needs_path else factory(**options)

    def option_names(self) -> tuple[str, ...] | None:
        """The keyword arguments the factory takes (``source.options`` keys), or None when it takes any.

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

    def check_options(self, options: Mapping[str, Any], where: str = "source.options") -> None:
        """:class:`InputError` naming ``<where>.<key>`` for a key the factory does not take (listing those it takes)."""
        accepted = self.option_names()
        if accepted is None:
            return
        for key in options:
            if key not in accepted:
                raise InputError(
                    f"{where}.{key}: not an option of source type '{self.name}'; accepted: {', '.join(accepted)}"
                )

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
            ),
            SourceType(
                "3dmatch",
                f"{_REPLAY}.threedmatch:ThreeDMatchSource",
                "replay of a 3DMatch / 7-Scenes scan folder (also the recorder's output)",
                needs_path=True,
                aliases={"7scenes": "3dmatch"},
                camera_option="camera",
            ),
            SourceType(
                "tum",
                f"{_REPLAY}.tum:TUMSource",
                "replay of a TUM RGB-D sequence (rgb.txt + depth.txt)",
                needs_path=True,
                camera_option="K",
            ),
            SourceType(
                "kitti",
                f"{_REPLAY}.kitti:KittiSource",
                "replay of KITTI camera + Velodyne (object split, or odometry with split=odometry)",
                needs_path=True,
                formats={"kitti-object": {"split": "object"}, "kitti-odometry": {"split": "odometry"}},
                aliases={"kitti": "kitti-object"},
            ),
            SourceType(
                "redwood",
                f"{_REPLAY}.redwood:RedwoodSource",
                "replay of a Redwood / Open3D RGB-D folder",
                needs_path=True,
                camera_option="camera",
            ),
            SourceType(
                "oak",
                "dinoreg_edge.devices.oak:OakSource",
                "live Luxonis OAK stereo RGB-D camera (depthai v3)",
                live=True,
            ),
            SourceType(
                "realsense",
                "dinoreg_edge.devices.realsense:RealSenseSource",
                "live Intel RealSense RGB-D camera",
                live=True,
            ),
            SourceType(
                "serial_lidar",
                "dinoreg_edge.devices.lidar:SerialLidarSource",
                "live serial LiDAR (LD06 / LD19, Unitree L2) with a camera",
                live=True,
                color=False,
                camera=False,
            ),
        )
    }
)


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

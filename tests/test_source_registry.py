"""The frame-source registry (devices/registry.py) is the one list of source types: deploy.yaml's
schema, the run loop, replay.open_source and the README all agree with it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dinoreg_edge.app.deploy_config import load_deploy_config
from dinoreg_edge.app.run import make_source
from dinoreg_edge.devices import replay
from dinoreg_edge.devices.base import FrameSource
from dinoreg_edge.devices.registry import (
    SOURCES,
    UnknownSourceError,
    get_source_type,
    replay_formats,
    replay_prefixes,
    source_names,
)
from dinoreg_edge.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def _readme_source_list() -> str:
    """The parenthesised list after "the frame source (" in the README's streaming section, one line."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Streaming: `run` and `deploy.yaml`", 1)[1].split("\n## ", 1)[0]
    start = end = section.index("the frame source (") + len("the frame source (")
    depth = 1
    while depth:
        depth += {"(": 1, ")": -1}.get(section[end], 0)
        end += 1
    return " ".join(section[start : end - 1].split())


def _ticked(text: str) -> list[str]:
    return re.findall(r"`([\w-]+)`", text)


def _config(tmp_path: Path, source: dict) -> Path:
    path = tmp_path / "deploy.yaml"
    path.write_text(yaml.safe_dump({"bundle": "b", "source": source}))
    return path


def test_readme_lists_the_registered_sources_with_their_facts():
    listed = _readme_source_list()
    assert _ticked(listed) == list(source_names()), listed
    replayed = re.search(r"replay of (.*?) folders", listed).group(1)
    assert set(_ticked(replayed)) == {n for n, s in SOURCES.items() if s.needs_path}
    assert set(_ticked(listed.split(" live ", 1)[1])) == {n for n, s in SOURCES.items() if s.live}


def test_deploy_yaml_comment_lists_the_registered_sources():
    line = next(x for x in (ROOT / "deploy.yaml").read_text().splitlines() if x.strip().startswith("type:"))
    assert [n.strip() for n in line.split("#", 1)[1].split("|")] == list(source_names())


@pytest.mark.parametrize("name", source_names())
def test_deploy_config_accepts_every_registered_source(tmp_path, name):
    assert load_deploy_config(_config(tmp_path, {"type": name})).source.type == name


@pytest.mark.parametrize("name", ["webcam", "SYNTHETIC", "kitti-odometry", "7scenes", ""])
def test_deploy_config_rejects_unregistered_sources_naming_field_and_choices(tmp_path, name):
    with pytest.raises(InputError, match=r"source\.type") as exc:
        load_deploy_config(_config(tmp_path, {"type": name}))
    assert all(n in str(exc.value) for n in source_names())
    with pytest.raises(UnknownSourceError, match="registered: " + ", ".join(source_names())):
        get_source_type(name)


def test_every_factory_is_a_frame_source_and_every_entry_is_described():
    for name, s in SOURCES.items():
        assert s.name == name and s.description and "\n" not in s.description
        assert not (s.live and s.needs_path), name
        cls = s.load()
        assert isinstance(cls, type) and issubclass(cls, FrameSource), name


def test_sources_are_imported_only_when_used():
    code = (
        "import sys; from dinoreg_edge.app.deploy_config import load_deploy_config; import dinoreg_edge.app.run; "
        f"load_deploy_config({str(ROOT / 'deploy.yaml')!r}); "
        "mods = [m for m in sys.modules if m.split('.')[0] in ('depthai', 'pyrealsense2', 'serial') "
        "or m.startswith(('dinoreg_edge.devices.oak', 'dinoreg_edge.devices.realsense', "
        "'dinoreg_edge.devices.lidar', 'dinoreg_edge.devices.synthetic', 'dinoreg_edge.devices.replay'))]; "
        "print(mods)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_replay_formats_come_from_the_registry():
    assert replay.FORMATS == tuple(replay_formats()) == ("3dmatch", "tum", "kitti-object", "kitti-odometry", "redwood")
    assert {fmt: s.name for fmt, (s, _) in replay_formats().items()} == {
        "3dmatch": "3dmatch",
        "tum": "tum",
        "kitti-object": "kitti",
        "kitti-odometry": "kitti",
        "redwood": "redwood",
    }
    assert replay_prefixes()["7scenes"] == "3dmatch" and replay_prefixes()["kitti"] == "kitti-object"
    assert set(replay_formats()) <= set(replay_prefixes())


@pytest.mark.parametrize(
    "uri, cls, split",
    [
        ("kitti:{}", replay.KittiSource, "object"),
        ("KITTI-odometry://{}", replay.KittiSource, "odometry"),
        ("kitti-object:{}", replay.KittiSource, "object"),
        ("tum:{}", replay.TUMSource, None),
        ("redwood://{}", replay.RedwoodSource, None),
        ("7scenes:{}", replay.ThreeDMatchSource, None),
        ("3dmatch:{}", replay.ThreeDMatchSource, None),
    ],
)
def test_open_source_prefix_builds_the_registered_reader(tmp_path, uri, cls, split):
    src = replay.open_source(uri.format(tmp_path))
    assert type(src) is cls
    if split is not None:
        assert src.split == split


def test_make_source_builds_from_the_registry(tmp_path):
    config = load_deploy_config(_config(tmp_path, {"type": "tum"}))
    with pytest.raises(InputError, match="source.path is required for source type 'tum'"):
        make_source(config)
    config = load_deploy_config(_config(tmp_path, {"type": "kitti", "path": "rec", "options": {"split": "odometry"}}))
    src = make_source(config)
    assert isinstance(src, replay.KittiSource) and src.split == "odometry" and src.root == tmp_path / "rec"
    config = load_deploy_config(_config(tmp_path, {"type": "synthetic", "options": {"num_frames": 2}}))
    assert type(make_source(config)).__name__ == "SyntheticSource"

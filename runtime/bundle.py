"""Bundle loading: manifest validation, sha256 checks and ONNX Runtime sessions (no torch).

A bundle is a folder with ``manifest.json`` and the subgraphs of :mod:`runtime.subgraphs`
(``visual.onnx`` — absent for geometry-only models — ``geometric.onnx``, ``fusion.onnx``,
``fine.onnx``); the manifest's subgraph names and input / output names are checked against that
registry. Every file's sha256 is checked against the manifest before a session is created,
so a corrupt or tampered file is named instead of failing somewhere inside ONNX Runtime.

What a manifest may point at is narrow on purpose (a bundle can come from anywhere): each
subgraph ``file`` is a bare ``*.onnx`` name inside the bundle folder, opened without following
symbolic links and only when it is a regular file; a graph whose initialisers live in external
data files is refused, since the manifest's sha256 covers the ``.onnx`` file alone (checked by a
minimal protobuf scan, :func:`external_tensors`, so the edge install needs no ``onnx`` package);
sessions are created from the very bytes that were hashed. At load every session's input and
output names, dtypes and ranks are checked against the manifest (whose names are the registry's),
so a swapped subgraph is named before the first pair instead of failing inside it.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from dinoreg_edge.core.documents import DocumentError, load_json
from dinoreg_edge.core.files import FileProblem, read_regular_file
from dinoreg_edge.errors import ConfigError, InputError
from dinoreg_edge.runtime.acceptance import AcceptanceRule
from dinoreg_edge.runtime.subgraphs import SUBGRAPH_NAMES, SUBGRAPHS, Layout, subgraphs_for
from dinoreg_edge.telemetry import disable_onnxruntime_telemetry

BUNDLE_FORMAT = "dinoreg-edge-bundle"
BUNDLE_FORMAT_VERSION = 1


class BundleError(InputError):
    """A bundle that is missing, malformed, corrupt or tampered with."""


class TensorInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    dtype: str
    shape: list[int | str]


# a subgraph file is a bare name in the bundle folder: no folders, no '..', no drive or absolute path
SUBGRAPH_FILE_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]*\.onnx$"


class SubgraphInfo(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str
    file: str
    inputs: list[TensorInfo]
    outputs: list[TensorInfo]
    precision: str = "fp32"
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    verification: dict[str, Any] = Field(default_factory=dict)

    @field_validator("name")
    @classmethod
    def _known(cls, name: str) -> str:
        if name not in SUBGRAPHS:
            raise ValueError(f"unknown subgraph {name!r}; expected one of {list(SUBGRAPH_NAMES)}")
        return name

    @field_validator("file")
    @classmethod
    def _inside(cls, file: str) -> str:
        if not re.fullmatch(SUBGRAPH_FILE_PATTERN, file):
            raise ValueError(
                f"{file!r} is not a file name inside the bundle folder (expected a bare name "
                "like 'fusion.onnx': no folders, '..' or absolute paths)"
            )
        return file


class ModelSection(BaseModel):
    """The keys of a manifest's ``model`` the runtime reads (``Manifest.model`` stays a plain dict)."""

    model_config = ConfigDict(extra="allow")
    config: dict[str, Any]
    preset: str | None = None
    max_superpoint_distance_m: float | None = Field(default=None, gt=0)
    tabulated_embedding: dict[str, Any] | None = None

    @field_validator("max_superpoint_distance_m")
    @classmethod
    def _finite(cls, value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise ValueError(f"must be a finite distance in metres, got {value}")
        return value


class Manifest(BaseModel):
    model_config = ConfigDict(extra="allow")
    format: Literal["dinoreg-edge-bundle"]
    format_version: int = Field(strict=True)  # 1.0, "1" and true are not versions
    model: dict[str, Any]
    subgraphs: list[SubgraphInfo]
    provenance: dict[str, Any] = Field(default_factory=dict)
    quantization: dict[str, Any] | None = None
    acceptance: dict[str, Any] | None = None  # the calibrated acceptance rule (runtime.acceptance)

    def subgraph(self, name: str) -> SubgraphInfo | None:
        return next((s for s in self.subgraphs if s.name == name), None)


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _validation_message(exc: ValidationError, prefix: str = "") -> str:
    """The first pydantic error as "field 'a.b': what was wrong (got VALUE)"; scalar values only."""
    first = exc.errors()[0]
    where = ".".join(str(p) for p in (prefix, *first["loc"]) if p != "")
    msg = first["msg"].removeprefix("Value error, ")
    value = first.get("input")
    shown = isinstance(value, (str, int, float, bool)) and first["type"] != "missing" and repr(value) not in msg
    return f"field '{where}': {msg}" + (f" (got {value!r:.80})" if shown else "")


def read_manifest(bundle_dir: str | Path) -> Manifest:
    """Parse and validate ``manifest.json`` of a bundle folder.

    Checks the schema, the format version (1 .. :data:`BUNDLE_FORMAT_VERSION`), the ``model``
    section and every model config field the runtime reads (:class:`~runtime.model_spec.RuntimeModelSpec`),
    and the subgraph list against the registry (:func:`check_subgraphs`); the first problem is raised
    as one :class:`BundleError` naming the manifest and the field.
    """
    from dinoreg_edge.runtime.model_spec import RuntimeModelSpec  # it imports this module

    bundle_dir = Path(bundle_dir)
    path = bundle_dir / "manifest.json"
    if not bundle_dir.is_dir():
        raise BundleError(f"bundle folder not found: {bundle_dir}")
    if not path.is_file():
        raise BundleError(f"{bundle_dir} is not a bundle: manifest.json is missing")
    try:
        raw = load_json(path)
    except DocumentError as exc:
        raise BundleError(str(exc)) from None
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as exc:
        raise BundleError(f"{path}: {_validation_message(exc)}") from None
    if manifest.format_version < 1:
        raise BundleError(
            f"{path}: field 'format_version': must be a version from 1 to {BUNDLE_FORMAT_VERSION}, "
            f"got {manifest.format_version}"
        )
    if manifest.format_version > BUNDLE_FORMAT_VERSION:
        raise BundleError(
            f"{path}: bundle format version {manifest.format_version} is newer than this runtime "
            f"supports ({BUNDLE_FORMAT_VERSION}); upgrade dinoreg-edge"
        )
    try:
        ModelSection.model_validate(manifest.model)
    except ValidationError as exc:
        raise BundleError(f"{path}: {_validation_message(exc, 'model')}") from None
    check_subgraphs(manifest, path)
    RuntimeModelSpec.from_config(manifest.model["config"], source=str(path))
    return manifest


def check_subgraphs(manifest: Manifest, path: Path | str = "manifest.json") -> None:
    """Each subgraph the model's layout needs is listed once, no other, each with its own file and the
    registry's input and output names."""
    try:
        layout = Layout.from_config(manifest.model.get("config") or {})
    except InputError as exc:
        raise BundleError(f"{path}: {exc}") from None
    names = [s.name for s in manifest.subgraphs]
    twice = sorted(n for n, k in Counter(names).items() if k > 1)
    if twice:
        raise BundleError(
            f"{path}: subgraph '{twice[0]}' is listed {names.count(twice[0])} times; a bundle lists each subgraph once"
        )
    files = [s.file for s in manifest.subgraphs]
    shared = sorted(f for f, k in Counter(files).items() if k > 1)
    if shared:
        users = [s.name for s in manifest.subgraphs if s.file == shared[0]]
        raise BundleError(f"{path}: subgraphs {users} all name file '{shared[0]}'; each needs its own")
    wanted = {s.name for s in subgraphs_for(layout)}
    missing = sorted(wanted - set(names))
    if missing:
        raise BundleError(f"{path}: subgraphs {missing} are not listed")
    extra = [n for n in names if n not in wanted]
    if extra:
        raise BundleError(
            f"{path}: subgraphs {extra} are listed, but a {layout.num_stages}-stage"
            f"{'' if layout.has_visual else ' geometry-only'} model has none"
        )
    for sub in manifest.subgraphs:
        entry = SUBGRAPHS[sub.name]
        for kind, got, want in (
            ("inputs", [t.name for t in sub.inputs], list(entry.input_names(layout))),
            ("outputs", [t.name for t in sub.outputs], list(entry.outputs)),
        ):
            if got != want:
                raise BundleError(
                    f"{path}: subgraph '{sub.name}' {kind} {got} are not the {want} this runtime "
                    f"expects (a {layout.num_stages}-stage{'' if layout.has_visual else ' geometry-only'} "
                    "model)"
                )


def read_subgraph(bundle_dir: str | Path, sub: SubgraphInfo) -> bytes:
    """The bytes of ``sub``'s file, checked: a regular file (not a link) in the bundle folder, with the
    manifest's sha256 and no external data.

    The same bytes go to ONNX Runtime (:class:`Bundle`), so what runs is what was hashed even if
    the folder changes after the check.
    """
    bundle_dir = Path(bundle_dir)
    path = bundle_dir.resolve() / sub.file  # sub.file is a bare name (SubgraphInfo), so this stays inside
    where = f"bundle {bundle_dir}: subgraph file {sub.file}"
    try:
        data = read_regular_file(path, follow_links=False)
    except FileProblem as problem:
        message = {
            "missing": "is missing",
            "link": "is a symbolic link; a bundle holds its subgraph files themselves",
            "not_regular": "is not a regular file",
        }.get(problem.kind, f"cannot be read ({problem.detail})")
        raise BundleError(f"{where} {message}") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != sub.sha256:
        raise BundleError(
            f"bundle {bundle_dir}: {sub.file} is corrupt or was modified (sha256 {digest[:12]}..., "
            f"manifest says {sub.sha256[:12]}...)"
        )
    try:
        external = external_tensors(data)
    except ValueError:
        raise BundleError(f"bundle {bundle_dir}: {sub.file} is not an ONNX model (malformed protobuf)") from None
    if external:
        name, location = external[0]
        raise BundleError(
            f"bundle {bundle_dir}: {sub.file} keeps tensor '{name}' in external data ({location!r}"
            f"{f' and {len(external) - 1} more' if len(external) > 1 else ''}), which the manifest's sha256 does "
            "not cover; export the subgraph as one self-contained .onnx file"
        )
    return data


def verify_bundle(bundle_dir: str | Path, manifest: Manifest | None = None) -> Manifest:
    """Check every subgraph file (:func:`read_subgraph`: inside the folder, a regular file, its sha256,
    no external data); raise naming the bad file."""
    bundle_dir = Path(bundle_dir)
    manifest = manifest or read_manifest(bundle_dir)
    for sub in manifest.subgraphs:
        read_subgraph(bundle_dir, sub)
    return manifest


# The fields of onnx.proto that can hold a TensorProto, directly or through nested graphs, nodes,
# attributes and functions: message -> {field number: message of that field}.
_TENSOR_PATHS: dict[str, dict[int, str]] = {
    "model": {7: "graph", 20: "training", 25: "function"},  # graph, training_info, functions
    "training": {1: "graph", 2: "graph"},  # initialization, algorithm
    "graph": {1: "node", 5: "tensor", 15: "sparse"},  # node, initializer, sparse_initializer
    "function": {7: "node", 11: "attribute"},  # node, attribute_proto
    "node": {5: "attribute"},
    "attribute": {5: "tensor", 6: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "sparse": {1: "tensor", 2: "tensor"},  # values, indices
}
_TENSOR_NAME, _TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION, _EXTERNAL = 8, 13, 14, 1


def _varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise ValueError("truncated varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _fields(buf: bytes, start: int, end: int):
    """(field number, varint value or None, payload start, payload end) of one protobuf message's fields."""
    pos = start
    while pos < end:
        key, pos = _varint(buf, pos, end)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos, end)
            yield field, value, pos, pos
            continue
        if wire == 2:
            n, pos = _varint(buf, pos, end)
            begin, pos = pos, pos + n
        elif wire in (1, 5):
            begin, pos = pos, pos + (8 if wire == 1 else 4)
        else:  # groups (3, 4) are not used by onnx.proto; 6, 7 do not exist
            raise ValueError(f"wire type {wire}")
        if pos > end:
            raise ValueError("field runs past its message")
        yield field, None, begin, pos


def external_tensors(data: bytes) -> list[tuple[str, str]]:
    """(tensor name, external location) of every tensor of a serialised ONNX model stored as external data.

    A minimal walk over the protobuf wire format (initialisers, sparse initialisers, Constant and
    other tensor attributes, nested graphs, functions, training graphs), so that no ``onnx``
    package is needed; tensor payloads are skipped, not decoded. Raises ValueError when ``data``
    is not well-formed protobuf.
    """
    found: list[tuple[str, str]] = []
    stack = [("model", 0, len(data))]
    while stack:
        kind, start, end = stack.pop()
        if kind != "tensor":
            children = _TENSOR_PATHS[kind]
            for field, _, begin, stop in _fields(data, start, end):
                if field in children:
                    stack.append((children[field], begin, stop))
            continue
        name, location, external = "", "", False
        for field, value, begin, stop in _fields(data, start, end):
            if field == _TENSOR_NAME:
                name = data[begin:stop].decode("utf-8", "replace")
            elif field == _TENSOR_DATA_LOCATION:
                external |= value == _EXTERNAL
            elif field == _TENSOR_EXTERNAL_DATA:  # StringStringEntryProto: key 1, value 2
                external = True
                entry = {f: data[b:e].decode("utf-8", "replace") for f, _, b, e in _fields(data, begin, stop)}
                if entry.get(1) == "location":
                    location = entry.get(2, "")
        if external:
            found.append((name, location))
    return found


# ONNX Runtime's element type names (NodeArg.type 'tensor(float)') -> the manifest's numpy names
_ORT_DTYPES = {"float": "float32", "double": "float64"}


def _ort_dtype(ort_type: str) -> str:
    inner = ort_type[len("tensor(") : -1] if ort_type.startswith("tensor(") and ort_type.endswith(")") else ort_type
    return _ORT_DTYPES.get(inner, inner)


def check_signature(session: Any, sub: SubgraphInfo, where: str) -> None:
    """The session's inputs (by name) and outputs (in order) have the manifest's dtypes and ranks.

    The manifest's names are the registry's (:func:`check_subgraphs`), so this also ties the graph to
    the registry. A dimension both fix must agree, and one the manifest leaves dynamic (a name) must
    not be fixed in the graph: the runtime feeds every point and patch count.
    """
    graph_in = {a.name: a for a in session.get_inputs()}
    graph_out = list(session.get_outputs())
    want_in = [t.name for t in sub.inputs]
    if set(graph_in) != set(want_in):
        raise BundleError(
            f"{where}: the graph's inputs {list(graph_in)} are not the manifest's {want_in} "
            f"(missing {[n for n in want_in if n not in graph_in]}, "
            f"unexpected {[n for n in graph_in if n not in want_in]})"
        )
    if [a.name for a in graph_out] != [t.name for t in sub.outputs]:
        raise BundleError(
            f"{where}: the graph's outputs {[a.name for a in graph_out]} are not the manifest's "
            f"{[t.name for t in sub.outputs]} (in this order)"
        )
    for kind, pairs in (
        ("input", [(t, graph_in[t.name]) for t in sub.inputs]),
        ("output", list(zip(sub.outputs, graph_out))),
    ):
        for want, got in pairs:
            dtype, shape = _ort_dtype(got.type), list(got.shape or [])
            bad = (
                dtype != want.dtype
                or len(shape) != len(want.shape)
                or any(
                    isinstance(g, int) and (g != w if isinstance(w, int) else True) for w, g in zip(want.shape, shape)
                )
            )
            if bad:
                raise BundleError(
                    f"{where}: {kind} '{want.name}' is {dtype} {shape} in the graph, the manifest says "
                    f"{want.dtype} {want.shape} (dtype, rank and fixed sizes must agree)"
                )


def make_session(path: str | Path | bytes, threads: int = 2, bounded_memory: bool = False):
    """An ONNX Runtime CPU session for one ``.onnx`` file (or its bytes) with the runtime's settings.

    ``threads`` intra-op threads, one inter-op thread, all graph optimisations, no busy-waiting;
    ``bounded_memory`` turns the CPU arena off (see :class:`Bundle`).
    """
    disable_onnxruntime_telemetry()  # a no-op after ``import dinoreg_edge``; here for embedders of this module
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.enable_cpu_mem_arena = not bounded_memory  # see the Bundle docstring
    # Do not busy-wait between ops: on a 2-core box the spinning threads would steal the
    # cores from the frame reader and numpy stages running beside the sessions.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    model = path if isinstance(path, bytes) else str(path)
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


class Bundle:
    """A verified bundle with one ONNX Runtime session per subgraph, each checked against the manifest.

    Args:
        bundle_dir: the bundle folder.
        threads: intra-op threads per session (the CPU budget; default 2).
        bounded_memory: allocate without ONNX Runtime's CPU arena. Point and superpoint counts change
            every frame and the arena keeps every peak it has seen, so a long stream's memory would
            only grow (measured: +180 MB over 13 pairs with the arena, flat without). The arena is
            faster (standard fusion graph 1222 vs 1368 ms, but 3.0 vs 0.5 GB RSS), so one-shot and
            benchmark use keep it; ``run`` streams use bounded memory.

    Every session is created here, from the verified bytes (:func:`read_subgraph`), and its
    signature checked (:func:`check_signature`): a bad subgraph is named at load, before any frame.
    Every user of a bundle runs all of its subgraphs, so this costs no more than lazy creation.
    """

    def __init__(self, bundle_dir: str | Path, threads: int = 2, bounded_memory: bool = False) -> None:
        self.dir = Path(bundle_dir)
        self.bounded_memory = bool(bounded_memory)
        self.threads = int(threads)
        if self.threads < 1:
            raise InputError(f"threads must be >= 1, got {threads}")
        self.manifest = read_manifest(self.dir)
        self.acceptance = self._acceptance_rule()
        self._sessions: dict[str, Any] = {}
        for sub in self.manifest.subgraphs:
            self._sessions[sub.name] = self._load(sub)

    def _load(self, sub: SubgraphInfo):
        data = read_subgraph(self.dir, sub)
        try:
            session = make_session(data, self.threads, self.bounded_memory)
        except Exception as exc:  # ORT raises its own exception types for bad graphs
            message = " ".join(str(exc).split())  # ORT messages can span lines
            raise BundleError(f"bundle {self.dir}: ONNX Runtime cannot load {sub.file}: {message}") from None
        check_signature(session, sub, f"bundle {self.dir}: {sub.file}")
        return session

    def _acceptance_rule(self) -> AcceptanceRule | None:
        """The manifest's calibrated acceptance rule, or None when it has none."""
        if self.manifest.acceptance is None:
            return None
        try:
            return AcceptanceRule.from_json(
                self.manifest.acceptance, f"{self.dir / 'manifest.json'}: field 'acceptance'"
            )
        except ConfigError as exc:
            raise BundleError(str(exc)) from None

    @property
    def config(self) -> dict[str, Any]:
        """The model config dict written by the exporter."""
        return self.manifest.model["config"]

    def has(self, name: str) -> bool:
        return self.manifest.subgraph(name) is not None

    def session(self, name: str):
        """The ONNX Runtime session of subgraph ``name`` (created and checked at load)."""
        if name not in self._sessions:
            raise BundleError(f"bundle {self.dir} has no '{name}' subgraph")
        return self._sessions[name]

    def run(self, name: str, feeds: dict[str, Any]) -> list[Any]:
        """Run subgraph ``name`` on named numpy inputs; returns its outputs in manifest order."""
        return self.session(name).run(None, feeds)


def update_manifest(bundle: str | Path, field: str, change: Callable[[Any], Any]) -> Path:
    """Replace the top-level ``field`` of ``bundle``'s manifest by ``change(its current value or None)``;
    the subgraph files and their hashes are untouched. Returns the manifest's path."""
    path = Path(bundle) / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest[field] = change(manifest.get(field))
    path.write_text(json.dumps(manifest, indent=2) + "\n")
    return path

"""Where a subgraph's time goes, by ONNX operator: ONNX Runtime's profiler on a real pair's inputs.

    dinoreg-edge bench subgraph-ops --bundle models/default-int8 --subgraph fusion [--runs 5]
        [--threads 2] [--json-out OUT.json]

The pair (redkitchen frames 0 and 20 when the shared data is there, else a synthetic pair) is
registered once with the runtime to capture each subgraph's feeds; then a profiling session of the
subgraph (the runtime's session settings, ``enable_profiling``) runs them ``--runs`` times and the
kernel times are summed per operator type and per node. Milliseconds are per run (the profiler's
own overhead included, so the total is a little above ``profile``'s stage time).
"""

from __future__ import annotations

import collections
import json
import tempfile
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import emit, moved_to_cli
from dinoreg_edge.core.threads import pin_process
from dinoreg_edge.errors import InputError


def capture_feeds(bundle: Path, threads: int) -> tuple[dict[str, dict[str, Any]], str]:
    """Each subgraph's feeds for one real (or synthetic) pair, and where the pair came from."""
    from dinoreg_edge.bench.profile import load_profile_pairs
    from dinoreg_edge.runtime.pipeline import Registrar

    registrar = Registrar(bundle, threads=threads, acceptance="off")
    pairs, source = load_profile_pairs(None, 1)
    pair = pairs[0]
    feeds: dict[str, dict[str, Any]] = {}
    run = registrar.bundle.run

    def capture(name: str, inputs: dict[str, Any]):
        feeds.setdefault(name, inputs)
        return run(name, inputs)

    registrar.bundle.run = capture
    registrar.register(
        registrar.prepare_rgbd(pair.ref_color, pair.ref_depth, pair.K),
        registrar.prepare_rgbd(pair.src_color, pair.src_depth, pair.K),
    )
    return feeds, source


def profile_ops(bundle: Path, subgraph: str, runs: int = 5, threads: int = 2) -> dict[str, Any]:
    """Per-operator and per-node kernel time (ms per run) of ``subgraph`` on a real pair's feeds."""
    import onnxruntime as ort

    from dinoreg_edge.runtime.bundle import Bundle, read_subgraph

    if runs < 1:
        raise InputError(f"--runs must be >= 1, got {runs}")
    manifest = Bundle(bundle, threads=threads).manifest
    sub = manifest.subgraph(subgraph)
    if sub is None:
        raise InputError(
            f"bundle {bundle} has no '{subgraph}' subgraph; it has {', '.join(s.name for s in manifest.subgraphs)}"
        )
    with pin_process(threads):
        feeds, source = capture_feeds(Path(bundle), threads)
        if subgraph not in feeds:
            raise InputError(f"the pair did not reach the '{subgraph}' subgraph (the registration stopped before it)")
        with tempfile.TemporaryDirectory(prefix="dinoreg-ortprof-") as tmp:
            options = ort.SessionOptions()
            options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # as the runtime
            options.enable_profiling = True
            options.profile_file_prefix = str(Path(tmp) / subgraph)
            session = ort.InferenceSession(
                read_subgraph(Path(bundle), sub), options, providers=["CPUExecutionProvider"]
            )
            session.run(None, feeds[subgraph])  # warm-up, in the profile too: subtracted below
            for _ in range(runs):
                session.run(None, feeds[subgraph])
            events = json.loads(Path(session.end_profiling()).read_text())
    by_op: collections.Counter[str] = collections.Counter()
    by_node: collections.Counter[str] = collections.Counter()
    node_runs: collections.Counter[str] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            node_runs[e["name"]] += 1
            by_op[e["args"]["op_name"]] += e["dur"]
            by_node[e["name"][: -len("_kernel_time")]] += e["dur"]
    total_runs = runs + 1
    scale = 1.0 / (total_runs * 1e3)  # microseconds summed over the runs -> ms per run
    total = sum(by_op.values()) * scale
    return {
        "bundle": str(bundle),
        "subgraph": subgraph,
        "precision": sub.precision,
        "runs": runs,
        "threads": threads,
        "data": source,
        "total_ms": round(total, 2),
        "ops": [
            {"op": op, "ms": round(us * scale, 2), "share": round(us * scale / total, 4) if total else 0.0}
            for op, us in by_op.most_common()
        ],
        "nodes": [{"node": n, "ms": round(us * scale, 2)} for n, us in by_node.most_common(20)],
    }


def subgraph_ops(
    bundle: Path, subgraph: str = "fusion", runs: int = 5, threads: int = 2, json_out: Path | None = None
) -> dict[str, Any]:
    """:func:`profile_ops`, printed: the JSON and a table of the 15 costliest operator types."""
    report = profile_ops(bundle, subgraph, runs, threads)
    rows = [(row["op"], f"{row['ms']:.1f}", f"{100 * row['share']:.1f} %") for row in report["ops"][:15]]
    emit(report, rows, ("operator", "ms per run", "share"), json_out)
    return report


if __name__ == "__main__":
    moved_to_cli("subgraph-ops")

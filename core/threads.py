"""Thread budgets: pin every math library (and, for measurements, the CPUs) of this process to N threads.

Two strengths: :func:`pin_threads` sets the thread counts (environment for libraries loaded later,
OpenCV, and PyTorch when it is already imported) and is what training, quantization and benchmarks
call first; :func:`pin_process` additionally restricts the CPU affinity and OpenBLAS's run-time thread
count for a measurement, and undoes everything afterwards (``dinoreg-edge profile``).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from dinoreg_edge.errors import InputError

# Read by OpenMP (Open3D, PyTorch), OpenBLAS and MKL when they start their pools.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def available_cpus() -> int:
    """CPUs this process may run on: its affinity mask (a container's or ``taskset``'s), else the machine's."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def bounded_threads(threads: int, what: str = "threads") -> int:
    """``threads``, at most :func:`available_cpus`; more warns once (``what`` names the setting) and uses the CPUs.

    Threads beyond the CPUs only contend: ``--threads 100000`` started 100 000 ONNX Runtime threads
    (past 120 s and 2 GB for one pair that takes 2 s on 2 threads).
    """
    cpus = available_cpus()
    if threads <= cpus:
        return threads
    message = f"{what} {threads} is more than the {cpus} CPU(s) this process may use; using {cpus}"
    warnings.warn(message, UserWarning, stacklevel=2)
    return cpus


KDTREE_PARALLEL_MIN = 100_000  # query points x neighbours below which one KD-tree thread is faster


def kdtree_workers(queries: int, neighbours: int, workers: int) -> int:
    """KD-tree query threads for ``queries`` points x ``neighbours`` each: ``workers``, or 1 for a small
    query, where starting the threads costs more than they save (measured on 2 cores: 3 000 nearest
    neighbours take 1.4 ms on one thread and 1.8 ms on two; 10 000 x 34 take 24 ms and 18 ms)."""
    return workers if queries * neighbours >= KDTREE_PARALLEL_MIN else 1


def pin_threads(threads: int) -> None:
    """Limit OpenMP / BLAS / OpenCV (and PyTorch, when it is already imported) to ``threads``.

    Call it before heavy imports where possible: Open3D reads ``OMP_NUM_THREADS`` when its OpenMP
    runtime starts. PyTorch is pinned only when the caller has already imported it, so torch-free
    callers never pull it in.
    """
    threads = int(threads)
    if threads < 1:
        raise InputError(f"threads must be >= 1, got {threads}")
    for var in THREAD_ENV:
        os.environ[var] = str(threads)
    import cv2

    cv2.setNumThreads(threads)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:  # only settable before torch starts its pools
            pass


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # not Linux: only the calling thread (and threads it creates later)
        return [0]


def _set_affinity_all(cpus: set[int]) -> None:
    for tid in _thread_ids():
        with contextlib.suppress(OSError):  # a thread may exit between listing and setting
            os.sched_setaffinity(tid, cpus)


def _openblas_handles() -> list[tuple[str, Callable[[int], None], Callable[[], int]]]:
    """(library, set_num_threads, get_num_threads) for every OpenBLAS loaded in this process."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and ".so" in line})
    except OSError:
        return []
    names = (
        ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
        ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
        ("openblas_set_num_threads", "openblas_get_num_threads"),
    )
    handles = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in names:
            setter, getter = getattr(lib, set_name, None), getattr(lib, get_name, None)
            if setter is not None and getter is not None:
                setter.argtypes, getter.restype = [ctypes.c_int], ctypes.c_int
                handles.append((Path(path).name, setter, getter))
                break
    return handles


@contextlib.contextmanager
def pin_process(threads: int) -> Iterator[dict[str, Any]]:
    """Pin this process to a ``threads``-CPU budget for the duration; yields what was pinned.

    See the module docstring for the list. Everything is restored on exit.
    """
    if threads < 1:
        raise InputError(f"threads must be >= 1, got {threads}")
    info: dict[str, Any] = {
        "threads": threads,
        "onnxruntime": {"intra_op_threads": threads, "inter_op_threads": 1},
        "kdtree_workers": threads,
    }
    old_env = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update({k: str(threads) for k in THREAD_ENV})
    info["env"] = {k: str(threads) for k in THREAD_ENV}
    old_cpus = None
    if hasattr(os, "sched_getaffinity") and hasattr(os, "sched_setaffinity"):
        available = os.sched_getaffinity(0)
        if len(available) > threads:
            old_cpus = set(available)
            cpus = set(sorted(available)[:threads])
            _set_affinity_all(cpus)
            info["affinity"] = {"cpus": sorted(cpus), "note": f"pinned from {len(available)} CPUs"}
        else:
            note = "process already limited to these CPUs"
            if len(available) < threads:
                note = f"only {len(available)} CPUs available: {threads} threads oversubscribe them"
            info["affinity"] = {"cpus": sorted(available), "note": note}
    else:
        info["affinity"] = {"cpus": None, "note": "os.sched_setaffinity unavailable on this platform"}
    blas, restore = [], []
    for name, setter, getter in _openblas_handles():
        with contextlib.suppress(Exception):
            before = int(getter())
            setter(threads)
            restore.append((setter, before))
            blas.append({"library": name, "threads": int(getter()), "was": before})
    info["openblas"] = blas
    try:
        yield info
    finally:
        for setter, before in restore:
            with contextlib.suppress(Exception):
                setter(before)
        if old_cpus is not None:
            _set_affinity_all(old_cpus)
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

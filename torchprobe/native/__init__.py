"""Native CPU kernels (C++, built with torch's extension tooling at first use).

``load()`` compiles the C++ sources here once per machine and torch version into
torch's extension cache (``TORCH_EXTENSIONS_DIR``, default
``~/.cache/torch_extensions``; a build holds a lock there, so processes that
start together build it once and the others wait, then load it; see
:func:`build_lock`) and returns the
module, or None where it cannot be built (no C++ compiler, no ninja): the torch
kernels in :mod:`torchprobe.fused` then run instead, with one warning saying why.
They stay the reference the native ones are tested against (tests/test_native.py).

Which one runs is ``planner.backend`` (:class:`torchprobe.config.PlannerConfig`):
``auto`` (native on the CPU when it builds), ``native`` (an error if it does
not), ``torch``.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Iterator, Optional

_SOURCES = tuple(Path(__file__).with_name(f)
                 for f in ("footprint.cpp", "objective.cpp", "check.cpp", "solve.cpp", "bodies.cpp", "inputs.cpp",
                           "prepare.cpp"))
#: headers the sources include: their digest is a build flag, so that torch's extension
#: cache (which hashes the sources and flags only) rebuilds when a header changes
_HEADERS = tuple(Path(__file__).with_name(f) for f in ("rows.h",))
_lock = threading.Lock()
#: [s] the longest a process waits for another's build (one takes about a minute) before
#: giving up on the native kernels
BUILD_WAIT_S = 900.0
_module: Any = None
_error: Optional[str] = None


class NativeBuildError(RuntimeError):
    """The native kernels could not be built (the message says why)."""


def load() -> Any:
    """``torch.ops.torchprobe`` with the compiled operators, or None if they cannot be
    built (the reason: :func:`build_error`)."""
    global _module, _error
    if _module is not None or _error is not None:
        return _module
    with _lock:
        if _module is None and _error is None:
            try:
                from torch.utils import cpp_extension

                _ninja_on_path()

                import torch

                # an operator library (torch.ops.torchprobe.*), not a Python module: no pybind11 to compile
                # -fno-trapping-math lets comparisons become selects in the simd loops and -fno-math-errno
                # sqrt an instruction (no FP traps nor errno are relied on; NaN and inf stay IEEE)
                digest = hashlib.sha1(b"".join(p.read_bytes() for p in _HEADERS)).hexdigest()[:16]
                suffix, isa = isa_flags()
                omp = openmp_flags()
                name = f"torchprobe_native{suffix}"
                with build_lock(name):
                    cpp_extension.load(name=name, sources=[str(p) for p in _SOURCES],
                                       extra_cflags=["-O3", *omp, "-fno-trapping-math", "-fno-math-errno",
                                                     *isa, f"-DTORCHPROBE_HEADERS={digest}"],
                                       extra_ldflags=[f for f in omp if f == "-fopenmp"], is_python_module=False,
                                       verbose=bool(os.environ.get("TORCHPROBE_NATIVE_VERBOSE")))
                _module = torch.ops.torchprobe
            except Exception as e:  # no compiler, no ninja, a failed build: the torch path runs
                _error = f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
    return _module


@contextlib.contextmanager
def build_lock(name: str, wait_s: float = BUILD_WAIT_S) -> Iterator[None]:
    """Hold extension ``name``'s build lock: an ``flock`` on a file in its build
    directory, which the kernel releases when the holder dies.

    torch's own lock is a file that every ``cpp_extension.load`` creates, even when
    nothing needs rebuilding, and that other processes wait on with no timeout: a
    process killed while holding it (an evaluation worker stopped mid-load) would make
    every later process wait forever. Every load here holds this lock around torch's, so a
    torch lock found while holding it was left by a killed process and is removed (with
    a warning). Waits at most ``wait_s`` for another process's build, then raises
    :class:`NativeBuildError` (``load`` then reports the kernels unavailable)."""
    from torch.utils import cpp_extension

    try:
        import fcntl
    except ImportError:  # not POSIX: torch's lock alone
        yield
        return
    folder = cpp_extension._get_build_directory(name, verbose=False)
    path = os.path.join(folder, "torchprobe.flock")
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise NativeBuildError(f"waited {wait_s:.0f} s for another process's build of {name} "
                                           f"(it holds {path})") from None
                time.sleep(0.05)
        stale = os.path.join(folder, "lock")
        if os.path.exists(stale):
            warnings.warn(f"torchprobe: removing the native build lock {stale}, left by a process killed "
                          "during its build", RuntimeWarning, stacklevel=3)
            with contextlib.suppress(FileNotFoundError):
                os.remove(stale)
        yield
    finally:
        os.close(fd)  # releases the flock


def isa_flags() -> tuple[str, list[str]]:
    """The build's name suffix and instruction-set flags on this CPU: AVX2 and FMA where
    torch finds them (the particle and step loops then run 8 floats wide, see
    docs/performance.md), else the x86-64 baseline. The name keeps the two builds apart, so
    that a cache shared by machines with different CPUs never loads one a CPU cannot run.
    ``TORCHPROBE_NATIVE_ISA=baseline`` builds the baseline anyway. FMA rounds a * b + c
    once, so the two builds differ in the last bits."""
    import platform

    import torch

    if os.environ.get("TORCHPROBE_NATIVE_ISA", "").strip().lower() == "baseline":
        return "", []
    if platform.machine().lower() in ("x86_64", "amd64") and torch.backends.cpu.get_cpu_capability() in ("AVX2",
                                                                                                         "AVX512"):
        return "_avx2", ["-mavx2", "-mfma"]
    return "", []


def openmp_flags() -> list[str]:
    """``-fopenmp`` where torch itself runs on OpenMP (its Linux builds), else
    ``-fopenmp-simd`` (the simd pragmas only). ATen's ``parallel_for`` is inlined into
    the kernels as an OpenMP parallel loop: compiled without ``-fopenmp`` it silently runs
    on one thread whatever ``torch.set_num_threads`` says. The library then links the
    ``libgomp.so.1`` that torch has already loaded, so the two share one thread pool and
    one thread count."""
    import platform

    import torch

    if platform.system() == "Linux" and torch.backends.openmp.is_available():
        return ["-fopenmp"]
    return ["-fopenmp-simd"]


def _ninja_on_path() -> None:
    """torch's build runs ``ninja`` from PATH: add the PyPI package's (a venv that is not
    activated has it outside PATH)."""
    try:
        import ninja
    except ImportError:
        return
    bin_dir = getattr(ninja, "BIN_DIR", None)
    if bin_dir and bin_dir not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")


def build_error() -> Optional[str]:
    """Why :func:`load` returned None (None if it built or was not tried)."""
    return _error


def resolve(backend: str, device: Any = "cpu") -> bool:
    """Whether ``backend`` (auto | native | torch) runs the native kernels on ``device``.
    ``native`` raises :class:`NativeBuildError` where they cannot run; ``auto`` falls
    back to torch with one warning. Cheap once loaded: the cost terms call it every
    Adam iteration."""
    if backend == "torch":
        return False
    on_cpu = (device.type if hasattr(device, "type") else str(device).split(":")[0]) == "cpu"
    if on_cpu and _module is not None:
        return True
    if backend == "native":
        if not on_cpu:
            raise NativeBuildError(f"planner.backend: native runs on the CPU only, got device {device}")
        if load() is None:
            raise NativeBuildError(f"planner.backend: native kernels could not be built ({_error})")
        return True
    if not on_cpu:
        return False
    if load() is None:
        _warn_once()
        return False
    return True


_warned = False


def _warn_once() -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(f"torchprobe: native kernels unavailable ({_error}); using the torch kernels "
                      "(planner.backend: torch silences this)", RuntimeWarning, stacklevel=3)

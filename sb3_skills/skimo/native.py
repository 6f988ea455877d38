"""The planner's one hand-written kernel: the bias and ELU of a hidden layer in one pass, in C.

At SkiMo's sizes (128 x 128 layers over 512 candidates) torch computes a hidden layer on a CPU as a matrix
product and then five passes over its output: the bias inside ``addmm``, then clamp, exp, subtract and maximum
(:func:`~sb3_skills.skimo.world_model.elu_`; torch's own ELU calls a scalar expm1 and is slower still). The
passes take about as long as the product, and PyTorch has no fused bias-and-ELU for CPUs (docs/benchmarks.md).
``bias_elu.c`` is that kernel. It is compiled on first use by the system's C compiler for the CPU it runs on
(``-march=native``) into a cache folder (``$SB3_SKILLS_CACHE``, default ``~/.cache/sb3-skills``), loaded with
ctypes, and checked against torch's ELU once per process. Without a compiler, if compiling or the check
fails (a warning says which), or with ``SB3_SKILLS_NATIVE=0``, the world model keeps the torch path; both give
ELU to float32 rounding (within 2e-7).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import torch as th

SOURCE = Path(__file__).with_name("bias_elu.c")
# -fno-math-errno and -fno-trapping-math let the compiler vectorise rintf and the comparisons; the kernel
# relies on no other relaxation of IEEE arithmetic (no -ffast-math: it could reorder the range reduction)
FLAGS = (
    "-O3",
    "-march=native",
    # x86 only (gcc's aarch64 refuses it): AVX-512 where the CPU has it, not just AVX2
    *(("-mprefer-vector-width=512",) if platform.machine().lower() in ("x86_64", "amd64") else ()),
    "-fopenmp-simd",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-shared",
    "-fPIC",
)
_TOLERANCE = 1e-6
_torch_path_only = False

BiasELU = Callable[[th.Tensor, th.Tensor], None]


def cache_dir() -> Path:
    """Where compiled kernels are kept: ``$SB3_SKILLS_CACHE``, else ``$XDG_CACHE_HOME/sb3-skills``."""
    if "SB3_SKILLS_CACHE" in os.environ:
        return Path(os.environ["SB3_SKILLS_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sb3-skills"


def _cpu_features() -> str:
    """The CPU's feature flags (what ``-march=native`` compiles for), so a cache shared between machines keeps
    one library per kind of CPU."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _compile(compiler: str) -> Path:
    """The shared library of ``bias_elu.c`` for this CPU and compiler, compiled unless already cached."""
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    digest = hashlib.sha256(
        "\0".join([SOURCE.read_text(), " ".join(FLAGS), compiler, version, _cpu_features()]).encode()
    ).hexdigest()[:16]
    library = cache_dir() / f"bias_elu-{digest}.so"
    if library.exists():
        return library
    library.parent.mkdir(parents=True, exist_ok=True)
    # compiled beside its final name and renamed: processes starting together (a Ray grid) never load a
    # half-written library
    handle, partial = tempfile.mkstemp(dir=library.parent, suffix=".so.partial")
    os.close(handle)
    try:
        result = subprocess.run(
            [compiler, *FLAGS, str(SOURCE), "-o", partial], capture_output=True, text=True, timeout=120
        )
        if result.returncode != 0:
            raise RuntimeError(result.stderr.strip().splitlines()[-1] if result.stderr.strip() else "failed")
        os.chmod(partial, 0o644)  # mkstemp's 0600 would keep a shared cache's other users out
        os.replace(partial, library)
    finally:
        Path(partial).unlink(missing_ok=True)
    return library


@functools.cache
def bias_elu_kernel() -> BiasELU | None:
    """``kernel(x, bias)``: x <- ELU(x + bias) in place, for a C-contiguous float32 CPU matrix x (rows, cols)
    and a contiguous bias of ``rows`` values; None where the torch path is to be used (see the module)."""
    if os.environ.get("SB3_SKILLS_NATIVE", "1") == "0":
        return None
    compiler = shutil.which(os.environ.get("CC", "cc"))
    if compiler is None:
        warnings.warn(
            "sb3_skills: no C compiler found (cc, or $CC), so SkiMo's planner computes its hidden layers "
            "with torch, about a quarter slower on a CPU; set SB3_SKILLS_NATIVE=0 to silence this.",
            stacklevel=2,
        )
        return None
    try:
        function = ctypes.CDLL(str(_compile(compiler))).bias_elu
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        warnings.warn(
            f"sb3_skills: could not build the planner's bias-and-ELU kernel with {compiler} ({error}); "
            "using the torch path, about a quarter slower on a CPU.",
            stacklevel=2,
        )
        return None
    function.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64]
    function.restype = None

    def kernel(x: th.Tensor, bias: th.Tensor) -> None:
        function(x.data_ptr(), bias.data_ptr(), x.shape[0], x.shape[1])

    generator = th.Generator().manual_seed(0)
    x = th.rand(16, 515, generator=generator) * 30.0 - 25.0  # both branches, the clamp, odd vector tails
    bias = th.randn(16, 1, generator=generator)
    expected, actual = th.nn.functional.elu(x + bias), x.clone()
    kernel(actual, bias)
    error = (actual - expected).abs().max().item()
    if not error <= _TOLERANCE:
        warnings.warn(
            f"sb3_skills: the compiled bias-and-ELU kernel is off by {error:.2g} against torch's ELU (more "
            f"than {_TOLERANCE:g}); using the torch path.",
            stacklevel=2,
        )
        return None
    return kernel


def active_kernel() -> BiasELU | None:
    """:func:`bias_elu_kernel`, or None inside :func:`torch_path`."""
    return None if _torch_path_only else bias_elu_kernel()


@contextlib.contextmanager
def torch_path() -> Iterator[None]:
    """Within it the world model computes its hidden layers with torch alone (to compare the two paths)."""
    global _torch_path_only
    previous, _torch_path_only = _torch_path_only, True
    try:
        yield
    finally:
        _torch_path_only = previous

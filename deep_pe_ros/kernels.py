"""Compute paths whose speed depends on the CPU or the device, chosen on the running machine.

SC2-PCR's second-order count is a product of 0/1 matrices. Three exact ways compute it: an int8 GEMM
with int32 sums (``torch._int_mm``), a float32 GEMM (exact below 2^24), and a sparse (CSR) row matrix
times the dense one (float32, exact for the same reason; its cost scales with the density of the rows,
a few per cent for the tight compatibility of low-overlap pairs). Which is fastest depends on the machine
by a factor of 30 either way: on CPUs with AMX or VNNI the int8 kernel wins by about 10x; on an
AVX2-only CPU torch's int8 kernel has no vector path and is about 30x *slower* than float32.

So the path is chosen per machine and device, once per process:
- a forced path (``count_gemm: int8 | float32 | sparse``, or ``DEEP_PE_COUNT_GEMM``) is taken as it is;
- otherwise a one-time probe (tens of ms) times the dense kernels on a representative shape (int8 only
  where the CPU has an int8 dot-product unit: VNNI, AMX, or a GPU), picks the faster dense one, and
  times the sparse product at two row densities to find the density below which it beats that one
  (its fixed cost included); each call then takes the sparse path when its rows are sparser than that.
Every path gives identical counts, so the choice changes speed only.

numpy's BLAS (the OpenBLAS that numpy and scipy wheels bundle) keeps its own thread pool, whose idle
threads spin for a while after every call. Our numpy GEMMs are small (S×9 by 9×N residuals, Kabsch sums),
but the spinning threads take the cores from the Open3D and torch work that follows: on a 2-core VM the
FPFH after a residual pass took 55-65 ms instead of 32, and the real 3DMatch pair 390 → 342 ms overall.
So while a pair registers numpy's BLAS runs on one thread (``blas_threads``, ``DEEP_PE_BLAS_THREADS``;
−1 leaves it as it is) and is restored afterwards; OpenBLAS splits a GEMM over its output, never over the
sum, so the floats are the same on any number of threads (``test_kernels.py`` checks a pair bit for bit).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, Iterator, Optional

COUNT_GEMM_PATHS = ("auto", "int8", "float32", "sparse")   # the count_gemm parameter's choices (Config)

DENSE = ("int8", "float32")
ENV = "DEEP_PE_COUNT_GEMM"
# Flags (Linux /proc/cpuinfo names) of CPUs with an int8 dot-product unit that torch's int8 GEMM uses.
INT8_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni", "asimddp", "i8mm")
PROBE_SHAPE = (256, 1024, 1024)      # m × k @ k × n: one seed chunk against a mid-sized correspondence set
PROBE_DENSITY = 0.05                 # of the probe's rows: the tight compatibility of a low-overlap pair
SPARSE_LOW_DENSITY = 0.01            # the sparse product is timed at this row density too (its fixed cost)
SPARSE_LOW = "sparse@1%"             # its key in the probe's timings


@dataclass
class Choice:
    """The path taken for one device, and why (logged on the node's start-up line and by ``--verbose``)."""

    path: str                    # the dense path (or the forced one)
    reason: str
    probe_ms: Dict[str, float] = field(default_factory=dict)
    sparse_below: float = 0.0    # row density under which the sparse product is faster (0: never)

    def path_for(self, density: float) -> str:
        return "sparse" if density < self.sparse_below else self.path

    def describe(self) -> str:
        probe = ", ".join(f"{k} {v:.1f} ms" for k, v in self.probe_ms.items())
        sparse = f", sparse below {self.sparse_below:.1%} density" if 0 < self.sparse_below < 1 else ""
        return f"count_gemm={self.path}{sparse} ({self.reason}{'; probe ' + probe if probe else ''})"


def cpu_flags(path: str = "/proc/cpuinfo") -> frozenset:
    """The CPU's feature flags (empty where /proc/cpuinfo is not there, e.g. macOS)."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def cpu_capability() -> str:
    """The vector ISA torch dispatches to on this CPU (``DEFAULT``, ``AVX2``, ``AVX512``, ...)."""
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # older torch
        return "unknown"


def fastest(timings_ms: Dict[str, float]) -> str:
    """The dense path with the smallest measured time; ties go to float32 (it has no shape constraints)."""
    dense = [p for p in sorted(timings_ms, key=lambda p: p != "float32") if p in DENSE]
    return min(dense, key=lambda p: timings_ms[p])


def sparse_crossover(timings_ms: Dict[str, float], density: float = PROBE_DENSITY) -> float:
    """The row density below which the sparse product beats the fastest dense one: the dense times do not
    depend on the density, the sparse one grows with it.

    With the sparse product timed at two densities (``density`` and ``SPARSE_LOW`` in the probe) its time
    is a + b·density: the fixed part a (the CSR conversion, the call) decides small products, and where a
    alone exceeds the dense time sparse never wins. (The former rule, time ∝ density, read a VNNI CPU's
    probe as "sparse below 1.8 %", and at N = 5000 the sparse product then took 40-90 ms a seed chunk
    where int8 took 13.) With one density only, that proportional rule stays.
    """
    if "sparse" not in timings_ms or timings_ms["sparse"] <= 0:
        return 0.0
    dense = timings_ms[fastest(timings_ms)]
    low = timings_ms.get(SPARSE_LOW)
    if low is None or low <= 0 or SPARSE_LOW_DENSITY >= density:
        return density * dense / timings_ms["sparse"]
    slope = (timings_ms["sparse"] - low) / (density - SPARSE_LOW_DENSITY)
    fixed = low - slope * SPARSE_LOW_DENSITY
    if slope <= 0:                                   # no measurable growth: the fixed part decides
        return 1.0 if fixed < dense else 0.0
    return float(min(1.0, max(0.0, (dense - fixed) / slope)))


def _int8_mm(A, B):
    import torch

    m, k = A.shape
    n = B.shape[1]
    pk, pn, pm = (-k) % 8, (-n) % 8, max(0, 17 - m)     # _int_mm wants k, n multiples of 8 and m > 16
    Ap = torch.nn.functional.pad(A, (0, pk, 0, pm)) if (pk or pm) else A
    Bp = torch.nn.functional.pad(B, (0, pn, 0, pk)) if (pk or pn) else B
    return torch._int_mm(Ap, Bp)[:m, :n]


def _float32_mm(A, B):
    """Also takes B already in float32 (``.float()`` of a float32 tensor is the tensor itself, no copy)."""
    return (A.float() @ B.float()).round_().int()


def _sparse_mm(A, B):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # torch: "Sparse CSR tensor support is in beta state"
        return (A.float().to_sparse_csr() @ B.float()).round_().int()


KERNELS: Dict[str, Callable] = {"int8": _int8_mm, "float32": _float32_mm, "sparse": _sparse_mm}


def measure(device, shape=PROBE_SHAPE, repeats: int = 3, paths=tuple(KERNELS)) -> Dict[str, float]:
    """Best-of-``repeats`` wall time (ms) of each of ``paths`` on random 0/1 matrices of ``shape`` (rows
    of density ``PROBE_DENSITY``; the sparse path also at ``SPARSE_LOW_DENSITY``, key ``SPARSE_LOW``); a
    path that raises (no int8 kernel for this device or shape) is left out.
    """
    import torch

    m, k, n = shape
    g = torch.Generator().manual_seed(0)
    u = torch.rand(m, k, generator=g)
    A = (u < PROBE_DENSITY).to(torch.int8).to(device)
    B = (torch.rand(k, n, generator=g) < PROBE_DENSITY).to(torch.int8).to(device)
    runs = [(name, name, A) for name in paths]
    if "sparse" in paths:                           # and at a low density: its fixed cost
        runs.append((SPARSE_LOW, "sparse", (u < SPARSE_LOW_DENSITY).to(torch.int8).to(device)))
    out = {}
    for key, name, A_ in runs:
        fn = KERNELS[name]
        try:
            fn(A_[:32], B[:, :64])                      # first-call costs out of the timing
            best = float("inf")
            for _ in range(repeats):
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                t0 = time.perf_counter()
                fn(A_, B)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                best = min(best, (time.perf_counter() - t0) * 1e3)
            out[key] = best
        except (RuntimeError, AttributeError, NotImplementedError):
            continue
    return out


def decide(device, forced: str = "auto", flags: Optional[frozenset] = None,
           timer: Callable = measure) -> Choice:
    """The count-GEMM path for ``device`` (see the module docstring for the rule)."""
    forced = (forced or "auto").lower()
    if forced not in COUNT_GEMM_PATHS:
        raise ValueError(f"count_gemm: unknown path {forced!r} (use {', '.join(COUNT_GEMM_PATHS)})")
    if forced != "auto":
        return Choice(forced, "forced", sparse_below=1.0 if forced == "sparse" else 0.0)
    paths = ("float32", "sparse")
    if device.type == "cpu":
        flags = cpu_flags() if flags is None else flags
        unit = sorted(set(flags) & set(INT8_FLAGS))
        reason = f"cpu {cpu_capability()}, " + ("/".join(unit) if unit else "no VNNI/AMX: int8 not tried")
    else:
        unit, reason = ["gpu"], str(device)
    if unit:
        paths = ("int8",) + paths
    timings = timer(device, paths=paths)
    if not any(p in timings for p in DENSE):
        return Choice("float32", reason + ", no dense kernel ran", timings)
    return Choice(fastest(timings), reason, timings, sparse_crossover(timings))


_lock = threading.Lock()
_chosen: Dict[tuple, Choice] = {}


def choice(device=None, forced: Optional[str] = None) -> Choice:
    """The path for ``device`` under ``forced`` (default: ``DEEP_PE_COUNT_GEMM`` or ``auto``), decided
    once per process and device.
    """
    import torch

    device = torch.device("cpu") if device is None else torch.device(device)
    forced = (forced if forced not in (None, "") else os.environ.get(ENV, "auto")).lower()
    key = (str(device), forced)
    with _lock:
        if key not in _chosen:
            _chosen[key] = decide(device, forced)
        return _chosen[key]


class CountProduct:
    """Exact A @ B of 0/1 int8 matrices as int32 counts for one right-hand side B and many row blocks A,
    each by the path chosen for B's device and A's density (B's float copy is made once, when needed).
    """

    def __init__(self, B, forced: Optional[str] = None):
        self.B = B
        self.choice = choice(B.device, forced)
        self._Bf = None

    def _float_b(self):
        if self._Bf is None:
            self._Bf = self.B.float()
        return self._Bf

    def path_for(self, A) -> str:
        c = self.choice
        return c.path_for(float(A.count_nonzero()) / max(1, A.numel())) if c.sparse_below > 0 else c.path

    def __call__(self, A):
        path = self.path_for(A)
        if path == "int8":
            try:
                return _int8_mm(A, self.B)
            except (RuntimeError, AttributeError):     # no int8 kernel for this shape: the exact alternative
                path = "float32"
        return KERNELS[path](A, self._float_b())


def count_product(A, B, forced: Optional[str] = None):
    """Exact A @ B of 0/1 int8 matrices as int32 counts (see ``CountProduct``)."""
    return CountProduct(B, forced)(A)


def describe(device=None, forced: Optional[str] = None, blas: int = 0) -> str:
    """One line for logs: the paths chosen on this machine (the count GEMM, numpy's BLAS threads)."""
    try:
        b = blas_choice(blas).describe()
    except ValueError as err:
        b = f"blas_threads=? ({err})"
    return f"{choice(device, forced).describe()}; {b}"


# --- numpy's BLAS threads (see the module docstring) -----------------------------------------------
BLAS_ENV = "DEEP_PE_BLAS_THREADS"
_blas_lock = threading.Lock()
_blas_ctl = None            # threadpoolctl controller of the loaded BLAS libraries; False: none to control
_blas_active = 0            # registrations inside blas_threads() right now (the limit is one per process)
_blas_limiter = None


@dataclass
class BlasChoice:
    """numpy's BLAS thread count while a pair registers (None: left as it is), and why."""

    threads: Optional[int]
    reason: str

    def describe(self) -> str:
        return f"blas_threads={'as is' if self.threads is None else self.threads} ({self.reason})"


def _blas_controller():
    """The BLAS libraries loaded so far (numpy's and scipy's OpenBLAS) as threadpoolctl sees them, or None."""
    global _blas_ctl
    with _blas_lock:
        if _blas_ctl is None:
            try:
                import scipy.spatial  # noqa: F401  (loads scipy's BLAS, so the controller sees it too)
                from threadpoolctl import ThreadpoolController

                _blas_ctl = ThreadpoolController().select(user_api="blas") or False
            except Exception:       # threadpoolctl missing or failing: speed only, never an error
                _blas_ctl = False
        return _blas_ctl or None


def blas_choice(requested: int = 0, env: Optional[str] = None) -> BlasChoice:
    """The rule: ``requested`` > 0 is taken as it is, −1 leaves the pools alone, 0 (auto) means
    ``DEEP_PE_BLAS_THREADS`` when set, else one thread where there is a threaded BLAS to limit.
    """
    env = os.environ.get(BLAS_ENV, "") if env is None else env
    forced = "forced"
    if requested == 0 and env.strip():
        try:
            requested = int(env)
        except ValueError:
            raise ValueError(f"{BLAS_ENV}: not an integer: {env!r}") from None
        forced = BLAS_ENV
    if requested < -1:
        raise ValueError(f"blas_threads must be -1, 0 or a thread count, not {requested}")
    if requested == -1:
        return BlasChoice(None, "left as it is")
    ctl = _blas_controller()
    if ctl is None:
        return BlasChoice(None, "no BLAS pool found (threadpoolctl not installed or nothing loaded)")
    if requested > 0:
        return BlasChoice(requested, forced)
    found = sorted({f"{c.internal_api} {c.num_threads}" for c in ctl.lib_controllers})
    return BlasChoice(1, f"auto: numpy's {', '.join(found)} threads spin between calls and take the cores "
                         "from Open3D and torch")


@contextlib.contextmanager
def blas_threads(requested: int = 0) -> Iterator[BlasChoice]:
    """Run numpy's BLAS on ``blas_choice(requested).threads`` threads for the ``with`` body, then restored.

    Nested and concurrent bodies share one limit: the first sets it, the last out restores the pools.
    """
    global _blas_active, _blas_limiter
    choice_ = blas_choice(requested)
    if choice_.threads is None:
        yield choice_
        return
    ctl = _blas_controller()
    with _blas_lock:
        if _blas_active == 0:
            _blas_limiter = ctl.limit(limits=choice_.threads)
        _blas_active += 1
    try:
        yield choice_
    finally:
        with _blas_lock:
            _blas_active -= 1
            if _blas_active == 0 and _blas_limiter is not None:
                _blas_limiter.restore_original_limits()
                _blas_limiter = None

"""The machine-dependent compute paths: the dispatcher picks the faster measured path, a forced path is
taken as it is, and every path gives identical counts (so the choice can never change a result).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_sc2pcr import _problem

from deep_pe_ros import kernels, sc2pcr
from deep_pe_ros.config import COUNT_GEMM_PATHS, Config, ConfigError

CPU = torch.device("cpu")


def _fake_timer(timings):
    calls = []

    def timer(device, paths):
        calls.append(tuple(paths))
        return {p: t for p, t in timings.items() if p in paths}
    return timer, calls


@pytest.mark.parametrize("timings,want", [
    ({"int8": 3.0, "float32": 30.0}, "int8"),          # an AMX / VNNI CPU
    ({"int8": 8100.0, "float32": 170.0}, "float32"),   # an AVX2 CPU where int8 has a unit flag but no speed
    ({"int8": 5.0, "float32": 5.0}, "float32"),        # a tie goes to float32
    ({"float32": 9.0}, "float32"),                     # no int8 kernel ran
])
def test_the_faster_measured_path_wins(timings, want):
    timer, calls = _fake_timer(timings)
    c = kernels.decide(CPU, "auto", flags=frozenset({"avx512_vnni", "avx2"}), timer=timer)
    assert c.path == want and c.probe_ms == timings and calls == [("int8", "float32", "sparse")]
    assert f"count_gemm={want}" in c.describe() and "avx512_vnni" in c.describe()
    assert c.sparse_below == 0.0          # sparse was not measured: never taken


def test_no_int8_unit_means_int8_is_not_tried():
    timer, calls = _fake_timer({"int8": 1.0, "float32": 100.0})
    c = kernels.decide(CPU, "auto", flags=frozenset({"avx2", "fma"}), timer=timer)
    assert c.path == "float32" and calls == [("float32", "sparse")] and "no VNNI/AMX" in c.reason


@pytest.mark.parametrize("sparse_ms,below", [(50.0, 0.10), (200.0, 0.025), (None, 0.0)])
def test_sparse_rows_below_the_measured_crossover(sparse_ms, below):
    """The sparse product's time grows with the row density (5 % in the probe), the dense ones' does not:
    with float32 at 100 ms and sparse at 50 ms, sparse wins below 10 %.
    """
    timer, _ = _fake_timer({"float32": 100.0} | ({"sparse": sparse_ms} if sparse_ms else {}))
    c = kernels.decide(CPU, "auto", flags=frozenset(), timer=timer)
    assert c.path == "float32" and c.sparse_below == pytest.approx(below)
    assert c.path_for(below * 0.9) == ("sparse" if below else "float32") and c.path_for(below * 1.1) == "float32"
    assert (f"sparse below {below:.1%}" in c.describe()) == bool(below)


@pytest.mark.parametrize("timings,below", [
    ({"float32": 100.0, "sparse": 50.0, kernels.SPARSE_LOW: 40.0}, 0.25),    # 37.5 ms fixed + 250 ms per unit
    ({"int8": 0.9, "float32": 5.3, "sparse": 2.5, kernels.SPARSE_LOW: 1.1}, 0.0043),   # a VNNI CPU's probe
    ({"int8": 0.5, "float32": 5.0, "sparse": 2.5, kernels.SPARSE_LOW: 1.0}, 0.0),     # fixed cost > int8
    ({"float32": 10.0, "sparse": 3.0, kernels.SPARSE_LOW: 3.0}, 1.0),                 # flat and cheaper
])
def test_sparse_crossover_counts_the_fixed_cost(timings, below):
    """Timed at two densities, the sparse product is a fixed cost plus a part that grows with the density:
    where the fixed part alone exceeds the dense product, sparse rows never take the sparse path.
    """
    def timer(device, paths):         # as measure(): the sparse product at both densities when asked for
        return {p: v for p, v in timings.items() if p in paths or (p == kernels.SPARSE_LOW and "sparse" in paths)}
    c = kernels.decide(CPU, "auto", flags=frozenset({"avx512_vnni"}), timer=timer)
    assert c.sparse_below == pytest.approx(below, abs=1e-4)
    if below == 0.0:
        assert c.path_for(1e-6) == c.path


def test_the_probe_times_the_sparse_product_at_both_densities():
    ms = kernels.measure(CPU, shape=(32, 64, 64), repeats=1, paths=("float32", "sparse"))
    assert set(ms) == {"float32", "sparse", kernels.SPARSE_LOW}


@pytest.mark.parametrize("path", ["int8", "float32", "sparse"])
def test_a_forced_path_is_taken_without_a_probe(path):
    timer, calls = _fake_timer({"int8": 1.0, "float32": 100.0})
    c = kernels.decide(CPU, path, flags=frozenset(), timer=timer)
    assert calls == [] and c.path_for(0.01) == c.path_for(0.9) == path


def test_unknown_path_is_refused():
    with pytest.raises(ValueError, match="count_gemm"):
        kernels.decide(CPU, "int4")
    with pytest.raises(ConfigError, match="count_gemm"):
        Config(count_gemm="int4").validate()
    assert COUNT_GEMM_PATHS == kernels.COUNT_GEMM_PATHS


def test_no_kernel_ran_falls_back_to_float32():
    timer, _ = _fake_timer({})
    c = kernels.decide(torch.device("cpu"), "auto", flags=frozenset({"amx_int8"}), timer=timer)
    assert c.path == "float32" and c.sparse_below == 0.0


def test_cpu_flags_reads_cpuinfo(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512_vnni\n\nprocessor\t: 1\nflags\t\t: fpu avx2 avx512_vnni\n")
    assert kernels.cpu_flags(str(f)) == {"fpu", "avx2", "avx512_vnni"}
    assert kernels.cpu_flags(str(tmp_path / "missing")) == frozenset()


def test_the_real_measurement_times_both_paths_on_this_machine():
    ms = kernels.measure(CPU, shape=(32, 64, 64), repeats=1)
    assert {"float32", "sparse"} <= set(ms) <= {"int8", "float32", "sparse", kernels.SPARSE_LOW}
    assert all(v > 0 for v in ms.values())


@pytest.mark.parametrize("m,k,n", [(5, 13, 7), (40, 1001, 999), (64, 2504, 600), (17, 8, 16)])
@pytest.mark.parametrize("path", ["int8", "float32", "sparse", "auto"])
def test_every_path_gives_exact_counts(m, k, n, path):
    rng = np.random.default_rng(m + k + n)
    A = torch.as_tensor(rng.random((m, k)) < 0.3).to(torch.int8)
    B = torch.as_tensor(rng.random((k, n)) < 0.3).to(torch.int8)
    got = kernels.count_product(A, B, path)
    assert got.dtype == torch.int32 and tuple(got.shape) == (m, n)
    assert torch.equal(got.double(), A.double() @ B.double())


def test_full_size_count_is_exact_on_the_chosen_path():
    rng = np.random.default_rng(1)
    A = torch.as_tensor(rng.random((256, 2500)) < 0.3).to(torch.int8)
    B = torch.as_tensor(rng.random((2500, 2500)) < 0.3).to(torch.int8)
    assert torch.equal(kernels.count_product(A, B).double(), A.double() @ B.double())


def test_sc2pcr_candidates_do_not_depend_on_the_path():
    P, Q, *_ = _problem(400, outlier_ratio=0.7, seed=3)
    a = sc2pcr.generate(P, Q, 0.1, 0.1, count_gemm="float32", device="cpu")
    for path in ("int8", "sparse", "auto"):
        b = sc2pcr.generate(P, Q, 0.1, 0.1, count_gemm=path, device="cpu")
        np.testing.assert_array_equal(a.seeds, b.seeds)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)


def test_count_product_takes_the_sparse_path_for_sparse_rows(monkeypatch):
    B = torch.as_tensor(np.random.default_rng(0).random((64, 64)) < 0.3).to(torch.int8)
    cp = kernels.CountProduct(B, "float32")
    monkeypatch.setattr(cp, "choice", kernels.Choice("float32", "test", sparse_below=0.1))
    sparse_rows, dense_rows = B.clone(), B.clone()
    sparse_rows[:, 3:] = 0                                   # 3 of 64 columns: under 10 %
    assert cp.path_for(sparse_rows) == "sparse" and cp.path_for(dense_rows) == "float32"
    for A in (sparse_rows, dense_rows):
        assert torch.equal(cp(A).double(), A.double() @ B.double())


def test_choice_is_made_once_per_process_and_logged(monkeypatch):
    monkeypatch.setattr(kernels, "_chosen", {})
    seen = []
    monkeypatch.setattr(kernels, "decide", lambda d, f: seen.append(f) or kernels.Choice("float32", "test"))
    monkeypatch.delenv(kernels.ENV, raising=False)
    assert kernels.describe("cpu").startswith("count_gemm=float32 (test); blas_threads=")
    kernels.describe("cpu")
    monkeypatch.setenv(kernels.ENV, "int8")
    kernels.choice("cpu")
    assert seen == ["auto", "int8"]


# --- numpy's BLAS threads while a pair registers -------------------------------------------------------
def _blas_counts():
    from threadpoolctl import threadpool_info

    return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}


def test_blas_choice_rule():
    assert kernels.blas_choice(-1, env="").threads is None                 # left as it is
    assert kernels.blas_choice(-1, env="4").threads is None                # a forced value beats the env
    auto = kernels.blas_choice(0, env="")
    assert auto.threads == 1 and auto.reason.startswith("auto: numpy's openblas")
    assert kernels.blas_choice(3, env="").describe() == "blas_threads=3 (forced)"
    assert kernels.blas_choice(0, env="2").describe() == f"blas_threads=2 ({kernels.BLAS_ENV})"
    with pytest.raises(ValueError, match=kernels.BLAS_ENV):
        kernels.blas_choice(0, env="two")
    with pytest.raises(ValueError, match="blas_threads"):
        kernels.blas_choice(-2, env="")
    with pytest.raises(ConfigError, match="blas_threads"):
        Config(blas_threads=-5).validate()


def test_blas_threads_limit_the_pools_inside_and_restore_them(monkeypatch):
    from threadpoolctl import threadpool_limits

    monkeypatch.delenv(kernels.BLAS_ENV, raising=False)
    with threadpool_limits(limits=2, user_api="blas"):      # a two-thread pool, as on any multi-core machine
        assert _blas_counts() == {2}
        with kernels.blas_threads(0) as c:
            assert c.threads == 1 and _blas_counts() == {1}
            with kernels.blas_threads(0):                    # nested: one limit, counted
                assert _blas_counts() == {1}
            assert _blas_counts() == {1}                     # the inner exit does not restore
        assert _blas_counts() == {2}
        with kernels.blas_threads(-1) as c:
            assert c.threads is None and _blas_counts() == {2}
        with kernels.blas_threads(3):
            assert _blas_counts() == {3}
        assert _blas_counts() == {2}


def test_a_pair_registers_bit_for_bit_on_any_number_of_blas_threads(real_pair, monkeypatch):
    """The limit changes speed only: OpenBLAS splits a product over its output, never over the sum."""
    from threadpoolctl import threadpool_limits

    from deep_pe_ros.config import preset
    from deep_pe_ros.pipeline import Pipeline

    monkeypatch.delenv(kernels.BLAS_ENV, raising=False)
    cfg = preset("indoor")
    with threadpool_limits(limits=2, user_api="blas"):
        runs = [Pipeline(cfg.replace(blas_threads=n), warmup=False).register(real_pair["src"], real_pair["tgt"])
                for n in (-1, 0)]                            # two threads as they are; auto (one)
    a, b = runs
    assert np.array_equal(a.transform, b.transform) and a.confidence == b.confidence
    for field in ("cc", "scores", "confidences", "shortlist"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert np.array_equal(a.candidates.R, b.candidates.R) and np.array_equal(a.candidates.t, b.candidates.t)

"""``attnops bench`` and ``attnops.timing``: rows for every implementation, honest bookkeeping.

No test asserts a duration: the machine may be shared. They check that every implementation
that can run here gets a row, that the others are listed with their reasons, and that the
numbers in a row agree with each other (GFLOP/s = FLOPs / time, the output matches the
reference, ...).
"""

from __future__ import annotations

import json
import math

import pytest
import torch

import attnops
from attnops import timing
from attnops.bench import SHAPES, make_case, run_bench
from attnops.cli import main as attnops_main
from attnops.registry import Implementation

FAMILIES = ["global", "shifted_window", "early_fusion", "deformable"]


def _runs_here(family: str, impl: str, backward: bool = False) -> bool:
    case = make_case(
        family,
        SHAPES[family]["small"],
        SHAPES[family]["small"].batch_for("cpu"),
        "cpu",
        torch.float32,
        requires_grad=backward,
    )
    record = attnops.registry.implementation(family, impl)
    with torch.set_grad_enabled(backward):
        return not record.not_supported_reasons(case.kwargs) and (record.differentiable or not backward)


@pytest.fixture(scope="module")
def small_bench(tmp_path_factory):
    """One CLI run on the small shape, CPU, float32; (stdout, rows from --json)."""
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
        rc = attnops_main(["bench", "--shape", "small", "--max-seconds", "0.02", "--threads", "1", "--json", str(path)])
    assert rc == 0
    return buf.getvalue(), json.loads(path.read_text())


def test_prints_a_row_for_every_implementation_that_runs_here(small_bench):
    out, _ = small_bench
    assert f"torch {torch.__version__}" in out and "1 threads" in out
    for family in FAMILIES:
        for impl in attnops.list_implementations(family):
            row = (
                f"| {family} | small | {impl} | cpu | float32 | {SHAPES[family]['small'].batch_for('cpu')} | forward |"
            )
            if _runs_here(family, impl):
                assert row in out, f"no row for {family}:{impl}"
            else:
                assert row not in out
                assert f"- {family} small {impl} cpu float32 forward: " in out, f"{family}:{impl} not explained"


def test_rows_are_consistent(small_bench):
    _, data = small_bench
    settings = data["settings"]
    assert settings["torch"] == str(torch.__version__) and settings["threads"] == 1
    assert settings["device"] == "cpu" and settings["dtypes"] == ["float32"]
    measured = [r for r in data["rows"] if not r["skipped"]]
    assert {r["family"] for r in measured} == set(FAMILIES)
    for r in measured:
        assert r["median_s"] > 0 and math.isfinite(r["median_s"])
        assert r["timing"]["runs"] >= 3 and r["timing"]["min_s"] <= r["median_s"] <= r["timing"]["max_s"]
        assert r["flops"] > 0, f"{r['family']}:{r['impl']} has no FLOP count"
        assert r["gflops"] == pytest.approx(r["flops"] / r["median_s"] / 1e9)
        if r["impl"] == "reference":
            assert r["speedup_vs_reference"] is None
        else:
            ref = next(x for x in measured if x["family"] == r["family"] and x["impl"] == "reference")
            assert r["speedup_vs_reference"] == pytest.approx(ref["median_s"] / r["median_s"])
            assert r["flops"] == ref["flops"]  # the same math, whichever implementation
            atol, rtol = attnops.registry.implementation(r["family"], r["impl"]).tolerances[torch.float32]
            assert r["max_abs_diff_vs_reference"] <= atol + rtol * 10, (r["family"], r["impl"])
            assert 0.0 <= r["rel_err_vs_reference"] <= 1e-4, (r["family"], r["impl"])
    deformable = [r for r in measured if r["family"] == "deformable"]
    assert all(r["flops_source"] == "attnops.flops formula" for r in deformable)


def test_backward_rows_and_skips():
    rows = run_bench(
        ["small", "coco-enc"],
        "cpu",
        ["float32"],
        backward=True,
        families=["global"],
        max_seconds=0.01,
        warmup=1,
        min_runs=1,
        memory=False,
    )
    measured = [r for r in rows if not r.skipped]
    passes = {(r.impl, r.pass_) for r in measured}
    for impl in attnops.list_implementations("global"):
        if _runs_here("global", impl, backward=True):
            assert (impl, "forward+backward") in passes and (impl, "forward") in passes
    fb = [r for r in measured if r.pass_ == "forward+backward"]
    fwd = {r.impl: r.flops for r in measured if r.pass_ == "forward"}
    assert all(r.flops >= 3 * fwd[r.impl] for r in fb)  # backward: at least two matmuls per forward one
    # a shape the family does not have is reported, not dropped
    (missing,) = [r for r in rows if r.shape == "coco-enc"]
    assert "no shape 'coco-enc' for global" in missing.skipped


def test_a_new_implementation_appears_in_the_bench():
    """A registered implementation (as a plugin would add) is benchmarked and compared."""
    from attnops.global_attention import global_attention_reference

    op = attnops.get("global")
    impl = Implementation(
        "global",
        "bench_test_copy",
        lambda **kw: global_attention_reference(**kw),
        devices=("cpu",),
        dtypes=(torch.float32,),
    )
    attnops.register_implementation(impl)
    try:
        rows = run_bench(
            ["small"],
            "cpu",
            ["float32", "float64"],
            families=["global"],
            max_seconds=0.01,
            warmup=1,
            min_runs=1,
            memory=False,
        )
    finally:
        del op.implementations["bench_test_copy"]
    ours = {r.dtype: r for r in rows if r.impl == "bench_test_copy"}
    assert ours["float32"].skipped is None and ours["float32"].max_abs_diff_vs_reference == 0.0
    assert ours["float32"].rel_err_vs_reference == 0.0
    assert ours["float32"].speedup_vs_reference > 0
    assert "dtype float64 not supported" in ours["float64"].skipped


def test_cli_errors(capsys):
    assert attnops_main(["bench", "--shape", "no-such-shape"]) == 2
    assert "unknown shape" in capsys.readouterr().err
    assert attnops_main(["bench", "--dtype", "float7"]) == 2
    assert "unknown dtype" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert attnops_main(["bench", "--device", "cuda"]) == 2
        assert "CUDA is not available" in capsys.readouterr().err
    assert attnops_main(["bench", "--list-shapes"]) == 0
    assert "ycbv-enc" in capsys.readouterr().out
    assert attnops_main(["list"]) == 0  # the existing command is unchanged


def test_measure_counts_runs_and_orders_statistics():
    calls = []
    t = timing.measure(lambda: calls.append(1), "cpu", warmup=2, min_runs=4, max_runs=6, max_seconds=10.0)
    assert 4 <= t.runs <= 6 and len(calls) == 2 + t.runs
    assert t.min_s <= t.median_s <= t.max_s and t.iqr_s >= 0 and t.method == "perf_counter"
    assert len(t.times_s) == t.runs and "times_s" not in t.to_dict()
    with pytest.raises(ValueError, match="min_runs"):
        timing.measure(lambda: None, min_runs=0)
    with pytest.raises(ValueError, match="cuda_graph"):
        timing.measure(lambda: None, "cpu", cuda_graph=True)


def test_cpu_peak_memory_sees_a_large_allocation():
    out, grown = timing.cpu_peak_rss_growth(lambda: float(torch.ones(16 * 2**20).sum()))  # 64 MiB
    if grown is None:
        pytest.skip("no /proc/self/clear_refs here: CPU peak memory is not measured")
    assert out == 16 * 2**20
    assert grown >= 48 * 2**20


def test_environment_records_what_timings_depend_on():
    env = timing.environment("cpu")
    assert env["torch"] == str(torch.__version__) and env["threads"] == torch.get_num_threads()
    assert env["device"] == "cpu" and env["cpu_count"] >= 1


@pytest.mark.gpu
def test_cuda_events_and_graphs():
    x = torch.randn(256, 256, device="cuda")
    t = timing.measure(lambda: x @ x, "cuda", warmup=2, min_runs=3, max_seconds=0.05, memory=True)
    assert t.method == "cuda_events" and t.peak_memory_bytes >= 256 * 256 * 4
    g = timing.measure(lambda: x @ x, "cuda", warmup=2, min_runs=3, max_seconds=0.05, cuda_graph=True)
    assert g.method == "cuda_graph" and g.runs >= 3


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--batch", "-2"], "--batch must be a positive integer"),
        (["--batch", "0"], "--batch must be a positive integer"),
        (["--impl", "nope"], "unknown --impl 'nope'"),
        (["--family", "global", "--impl", "torch"], "unknown --impl 'torch' for global"),
        (["--dtype", "int8"], "unknown dtype 'int8'"),
        (["--max-seconds", "0"], "--max-seconds must be positive"),
        (["--json", "/missing/dir/x.json"], "does not exist"),
        pytest.param(
            ["--cuda-graph"],
            "needs --device cuda",
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="on a GPU --cuda-graph is valid"),
        ),
    ],
)
def test_bench_rejects_bad_arguments_before_running(capsys, monkeypatch, argv, message):
    from attnops.bench import cli

    def must_not_run(*args, **kwargs):
        raise AssertionError("the benchmark ran before the arguments were checked")

    monkeypatch.setattr(cli, "run_bench", must_not_run)
    assert attnops_main(["bench", "--shape", "small", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("attnops bench: error: ") and message in err, err

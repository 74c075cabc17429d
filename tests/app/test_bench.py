"""hipexo bench reports every figure the issue names; it never fails on timing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.bench import BY_BINS, LOOP_FIELDS, CpuHogs, bench_loop_loaded, run_bench, spread
from app.cli import main
from controller.adaptation.replay import METHODS
from controller.core.config import load_config


def test_spread_reports_percentiles_in_order() -> None:
    s = spread([float(x) for x in range(101)])
    assert (s["min"], s["p25"], s["p50"], s["p75"], s["p99"], s["max"]) == (0, 25, 50, 75, 99, 100)


@pytest.mark.timeout(900)  # minutes of CPU; on a shared 2-core host, more
def test_bench_writes_every_measure(tmp_path: Path) -> None:
    out = tmp_path / "b"
    # Every section, with fewer repetitions than ``hipexo bench`` (the CLI: below).
    run_bench(
        load_config(),
        out,
        loop_s=3,
        eval_subjects=1,
        inference_ticks=400,
        update_reps=10,
        host_s=2.0,
        start_runs=0,  # the start bench runs a server: hipexo bench does it
        storage_year=(4, 2, 2),
    )
    r = json.loads((out / "bench.json").read_text())
    for way in ("streaming", "window", "torch"):
        assert {"p50", "p99", "max"} <= set(r["inference_us"][way])
    assert r["inference_us"]["faster"] in ("streaming", "window")
    for k in ("K0", "K1", "K4", "K16", "K64"):
        assert {"p50", "p99"} <= set(r["update_latency_ms"]["cached"][k])
    assert {"p50", "p99"} <= set(r["update_latency_ms"]["naive"]["K4"])
    assert r["update_latency_ms"]["bins_in_buffer"] >= 100
    assert {"duration_s", "missed_deadlines", "period_jitter_p99_ms"} <= set(r["loop"])
    assert r["loop"]["ticks"] > 250
    assert r["evaluation"]["realtime_factor"] > 0
    assert r["memory_mb"]["controller"] > 0 and r["memory_mb"]["adaptation"] > 0
    # A fresh process running both estimators from the export never imports torch.
    mem = r["memory_mb"]
    assert mem["estimator_numpy_imports_torch"] is False and mem["estimator_torch_imports_torch"]
    assert 0 < mem["estimator_numpy"] < mem["estimator_torch"]
    # The canary ran beside the loop, in the same seconds.
    canary = r["loop"]["canary"]
    assert canary["ticks"] > 100 and {"p50", "p99", "max"} <= set(canary["lateness_ms"])
    assert "missed_unexplained" in r["loop"]
    spin = r["host"]["sleep_then_spin"]
    assert 0 <= spin["spin_share"] <= 1 and spin["spin_margin_ms"] > 0
    for name in ("inference.png", "update_latency.png", "host_wake.png", "loop_vs_canary.png"):
        assert (out / name).stat().st_size > 1000
        assert f"]({name})" in (out / "bench.md").read_text()
    # The loop again beside two CPU hogs of its own: the same fields, side by side.
    assert set(LOOP_FIELDS) <= set(r["loop"]) and set(LOOP_FIELDS) <= set(r["loop_loaded"])
    assert r["loop_loaded"]["load"]["cpu_hogs"] == 2 and r["loop_loaded"]["load"]["hogs_ended"]
    assert {"policy", "priority", "cpu", "locked"} <= set(r["loop"]["scheduling"])
    for n in ("10", "100", "600"):
        assert {"p50", "p99"} <= set(r["update_latency_ms"]["by_bins"][n])
        assert {"p50", "p99"} <= set(r["update_latency_ms"]["by_bins_full_ranking"][n])
    assert "2 CPU hogs" in (out / "bench.md").read_text()
    # A bin holds two cycles of 80 float32 features: tens of kB.
    assert 20_000 < r["bytes_per_bin"] < 300_000
    assert "| update, cached, K4" in (out / "bench.md").read_text()
    storage = r["storage"]
    for key in ("snapshot_bytes_per_bin", "trial_snapshot_kb", "visit_db_mb", "year_db_mb"):
        assert storage[key] > 0
    assert (
        storage["resume_ms"] > 0 and "Storage: a simulated year" in (out / "bench.md").read_text()
    )
    # Every method of the registry, with the same fields; every miss with a cause.
    for method in METHODS:
        by = r["update_latency_ms"][method]["by_bins"]
        assert set(by) == {str(n) for n in BY_BINS} and {"p50", "p99"} <= set(by["600"])
    for run in ("loop", "loop_loaded"):
        causes = r[run]["miss_causes"]
        assert sum(causes.values()) == r[run]["missed_deadlines"] and "unknown" not in causes
    assert mem["controller_probe_locked_scipy_loaded"] is False
    assert 0 < mem["controller_probe_unlocked"] <= mem["controller_probe_locked"]


def test_cli_bench_refuses_a_bad_length(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["bench", "--loop-s", "-1"])
    assert "--loop-s" in capsys.readouterr().err


@pytest.mark.timeout(300)
def test_the_loaded_loop_reports_the_idle_fields_and_ends_its_hogs(tmp_path: Path) -> None:
    r = bench_loop_loaded(load_config(), 2.0, tmp_path, hogs=2)
    assert set(LOOP_FIELDS) <= set(r)
    load = r["load"]
    assert load["cpu_hogs"] == 2 and load["hogs_alive_at_end"] == 2  # they ran throughout
    assert load["hogs_ended"]
    for pid in load["pids"]:
        assert not Path(f"/proc/{pid}").exists()  # ended and reaped: nothing left over
    assert r["scheduling"]["policy"] in ("fifo", "other") and r["ticks"] > 100


def test_hogs_end_on_their_own_when_their_time_is_up() -> None:
    with CpuHogs(1, limit_s=0.5) as h:
        h.procs[0].wait(30)  # the hog's own limit, not the context's exit, ended it
        assert h.all_ended()


def test_the_hypervisors_share_is_read_from_proc_stat() -> None:
    """Steal: CPU time a virtual CPU wanted and the hypervisor gave to another machine
    (no policy inside the machine wins it back); reported beside every loop run."""
    from app.bench import cpu_steal, steal_pct

    now = cpu_steal()
    assert now is not None and 0 <= now[0] <= now[1]
    assert steal_pct((10, 100), (30, 300)) == 10.0
    assert steal_pct(None, now) is None and steal_pct(now, now) is None

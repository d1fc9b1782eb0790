"""bench/service_bench.py runs end to end at a tiny size and reports its JSON line."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench" / "service_bench.py"


def test_service_bench_small(capsys: pytest.CaptureFixture[str]) -> None:
    spec = importlib.util.spec_from_file_location("service_bench", BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(["--small", "--runs", "20", "--results", "40"])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last == out
    assert last["sweep_runs"] == 20 and last["table_results"] == 40
    assert last["sweep_1000_accept_s"] > 0 and last["table_10000_s"] > 0


def test_dashboard_bench_small(capsys: pytest.CaptureFixture[str]) -> None:
    from bench import dashboard_bench

    out = dashboard_bench.main(["--small"])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last == out
    assert last["runs"] == 100 and last["results_in_table"] == 98  # 2 % left queued
    assert last["metric_rows"] == 98 * 3 * 2 and last["html_s"] > 0 and last["table_s"] > 0
    assert last["page_requests_s"] >= last["table_s"] + last["compare_s"]

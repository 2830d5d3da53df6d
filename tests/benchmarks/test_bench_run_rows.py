"""bench.run's helpers: the load run's slowest abort, split where its time went; a bench run
in an interpreter of its own."""

from __future__ import annotations

import json

import pytest

from bench.run import _abort_split, fresh_interpreter


def test_the_slowest_abort_is_split_into_its_three_parts() -> None:
    load = {
        "abort_to_retracting_ms": [9.0, 62.7, 12.0],
        "abort_split_ms": [
            {"to_handler": 2.0, "server": 5.0, "to_client": 2.0},
            {"to_handler": 14.9, "server": 5.2, "to_client": 42.6},
            None,
        ],
    }
    assert _abort_split(load) == "62.7 ms = 14.9 / 5.2 / 42.6 ms"
    load["abort_split_ms"][1] = None
    assert _abort_split(load) == "62.7 ms (no server timeline)"


def test_no_aborts_or_an_older_result_is_not_available() -> None:
    assert _abort_split({}) == "n/a"
    assert _abort_split({"abort_to_retracting_ms": [5.0]}) == "n/a"  # before the splits


def test_a_bench_in_a_fresh_interpreter_returns_the_json_it_printed_last(tmp_path) -> None:
    doc = {"name": "abort_latency", "stages_ms": {"a->b": {"p50": 1.5}}, "aborts": 3}
    path = tmp_path / "report.json"
    path.write_text(json.dumps(doc))
    # json.tool prints the document indented: nested lines never start with a lone "{"
    assert fresh_interpreter("json.tool", [str(path)]) == doc
    with pytest.raises(RuntimeError, match="no_such_bench_module"):
        fresh_interpreter("no_such_bench_module", [])
    with pytest.raises(RuntimeError, match="without a JSON report"):
        fresh_interpreter("bench.abort_latency", ["--help"])  # usage text, no report

"""`mlvq bench service --mixed` end to end on a tiny setting: each slice size gets the frames'
rate alone and mixed and the small requests' percentiles (not asserted: the benchmark measures
them)."""

from __future__ import annotations

import json

from mlvq.cli import main


def test_mixed_load_smoke(tmp_path, capsys):
    out = tmp_path / "mixed.json"
    assert main(["bench", "service", "--mixed", "--backend", "numpy", "--seconds", "1.5",
                 "--mixed-rounds", "1",
                 "--frame-rows", "20000", "--mixed-slices", "5000,unsliced",
                 "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["mixed"]
    assert [r["slice_rows"] for r in rows] == ["5,000", "unsliced"]
    for r in rows:
        assert r["frames_alone"] > 0 and r["frames_mixed"] > 0 and r["small_requests_mixed"] > 0
        assert 0 < r["small_p50_mixed"] <= r["small_p99_mixed"]
    assert "small p99 mixed ms" in capsys.readouterr().out

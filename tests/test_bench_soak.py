"""`mlvq bench soak` end to end on a tiny setting (seconds): every answer is checked, the JSON
has what the README table reports. Its numbers are not asserted (the benchmark measures them)."""

from __future__ import annotations

import json

import pytest

from mlvq.cli import main


def test_soak_smoke(tmp_path, capsys):
    out = tmp_path / "soak.json"
    assert main(["bench", "soak", "--seconds", "4", "--clients", "4", "--backend", "numpy",
                 "--report-s", "2", "--warm-up-s", "1", "--max-growth-mb", "256",
                 "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["passed"] and result["lost"] == 0 and result["wrong"] == 0
    assert result["answers_ok"] > 0 and result["clients"] == 4
    assert result["rss_start_bytes"] <= result["rss_peak_bytes"]
    assert result["rss_end_bytes"] <= result["rss_peak_bytes"]
    assert len(result["intervals"]) >= 2
    # small and big requests (both sizes are sent within seconds) have their own p99
    assert result["p99_small_ms"] is not None and result["p99_big_ms"] is not None
    assert all("p99_small_ms" in row and "p99_big_ms" in row for row in result["intervals"])
    text = capsys.readouterr().out
    assert "RSS start" in text and "answers checked against the float64 reference" in text
    assert "p99 small ms" in text and "p99 big ms" in text


def test_percentiles_split_small_from_big():
    from mlvq.bench.soak import SMALL_ROWS, percentiles
    lat = [(1, 0.001)] * 99 + [(SMALL_ROWS, 0.002)] + [(SMALL_ROWS + 1, 1.0)] * 10
    got = percentiles(lat)
    assert got["p99_small_ms"] == pytest.approx(1.01) and got["p99_big_ms"] == 1000.0
    assert percentiles([])["p99_ms"] is None and percentiles(lat[:5])["p99_big_ms"] is None


def test_every_malformed_class_gets_its_status(tmp_path):
    """The soak's malformed requests and attacks, each once against `mlvq serve`: the status
    the soak expects of it (or, for the endless head, a close while it is still sent)."""
    import http.client
    import os
    from pathlib import Path

    from mlvq.bench.service import Server
    from mlvq.bench.soak import bad_requests
    from mlvq.materialset import default_material_path

    symlink = Path(f"/dev/shm/mlvq_soak_test_{os.getpid()}")
    symlink.symlink_to(default_material_path())
    server = Server(default_material_path(), "numpy", None, [])
    try:
        for path, body, headers, status in bad_requests("default", "default",
                                                        "/" + symlink.name):
            conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
            try:
                conn.request("POST", path, body=body, headers=headers)
                got = conn.getresponse().status
            except OSError:
                got = 431 if status == 431 else None
            finally:
                conn.close()
            assert got == status, (path[:80], headers.keys(), got, status)
    finally:
        server.stop()
        symlink.unlink()

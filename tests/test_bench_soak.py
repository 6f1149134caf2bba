"""`mlvq bench soak` end to end on a tiny setting (seconds): every answer is checked, the JSON
has what the README table reports. Its numbers are not asserted (the benchmark measures them)."""

from __future__ import annotations

import json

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
    text = capsys.readouterr().out
    assert "RSS start" in text and "answers checked against the float64 reference" in text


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

"""`mlvq compress` in a log: plain progress lines where stderr is not a terminal (--progress),
and a summary line whose time covers the whole command, --metrics included."""

from __future__ import annotations

import argparse
import io
import re

import pytest

from mlvq.encoder import cli
from mlvq.encoder.progress import Lines, mode


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_lines_come_at_intervals_and_when_the_stage_ends():
    out, clock = io.StringIO(), Clock()
    with Lines("search", 400, "texel", every=30, stream=out, clock=clock) as meter:
        meter.update(100)           # 0 s in: too soon for a line
        clock.now += 31
        meter.update(100)           # 31 s: 200 of 400 done, as long again to go
        clock.now += 10
        meter.update(100)           # 41 s: within the interval of the last line
        clock.now += 4
    assert out.getvalue().splitlines() == [
        "search: 200/400 texels (50%), 31 s, about 31 s left",
        "search: 300/400 texels, done in 45 s"]


def test_auto_means_bars_on_a_terminal_and_lines_elsewhere():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True
    assert mode("auto", Tty()) == "bar" and mode("auto", io.StringIO()) == "lines"
    assert mode("off") == "off" and mode("bar", io.StringIO()) == "bar"
    with pytest.raises(ValueError, match="unknown progress mode 'loud'"):
        mode("loud")


def _compress(tmp_path, *options: str) -> None:
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    src = tmp_path / "w.npz"
    args = parser.parse_args(["synth", str(src), "--kind", "tiles", "--size", "2"])
    assert args.func(args) == 0
    args = parser.parse_args(["compress", str(src), "-o", str(tmp_path / "o.mlvq"),
                              "--grid", "6,4,7,7", "--resample", "sample", *options])
    assert args.func(args) == 0


def test_compress_in_a_log_prints_plain_lines_and_times_everything(tmp_path, capsys):
    """stderr is not a terminal here (captured), as in a batch job's log: the default
    (--progress auto) prints each stage's lines; the summary's seconds are the sum of its
    stages, --metrics among them (it left out the metrics: 130.9 s for 4 min 23 s)."""
    _compress(tmp_path, "--metrics")
    captured = capsys.readouterr()
    stages = [line.split(":")[0] for line in captured.err.splitlines()]
    assert {"reading", "search", "scales", "writing"} <= set(stages), captured.err
    assert all(re.fullmatch(r"\w+: \d+/\d+ \w+(, done in \d+ s| \(\d+%\), .*)", line)
               for line in captured.err.splitlines()), captured.err
    summary = next(line for line in captured.out.splitlines() if "material(s)" in line)
    total, parts = re.search(r"source bytes, (\d+\.\d) s \(([^;]*);", summary).groups()
    seconds = dict((name, float(s)) for name, s in re.findall(r"(\w+) (\d+\.\d) s", parts))
    assert set(seconds) == {"reading", "compress", "metrics", "writing"}
    assert float(total) == pytest.approx(sum(seconds.values()), abs=0.21)  # each rounded


@pytest.mark.parametrize("options", [["--progress", "off"], ["--no-progress"]])
def test_progress_off_is_silent(tmp_path, capsys, options):
    _compress(tmp_path, *options)
    assert capsys.readouterr().err == ""

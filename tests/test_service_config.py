"""`mlvq serve` options: both forms of several --material, and the environment."""

from __future__ import annotations

import argparse

import pytest

from mlvq.service import cli
from mlvq.service.config import from_args


def parse(argv):
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    return parser.parse_args(["serve", *argv])


@pytest.mark.parametrize("argv", [["--material", "a.mlvq", "b.mlvq"],
                                  ["--material", "a.mlvq", "--material", "b.mlvq"]])
def test_several_materials_either_way(argv):
    assert from_args(parse(argv + ["--port", "9001"])).materials == ["a.mlvq", "b.mlvq"]


def test_materials_and_port_from_the_environment(monkeypatch):
    monkeypatch.setenv("MLVQ_MATERIALS", "x.mlvq:y.mlvq")
    monkeypatch.setenv("MLVQ_PORT", "9123")
    config = from_args(parse([]))
    assert config.materials == ["x.mlvq", "y.mlvq"] and config.port == 9123
    assert from_args(parse(["--material", "z.mlvq"])).materials == ["z.mlvq"]  # a flag wins


@pytest.mark.parametrize("value", ["0", "-5"])
def test_a_slice_of_no_rows_is_refused_in_one_line(value, monkeypatch, capsys):
    with pytest.raises(SystemExit):
        parse(["--slice-rows", value])
    assert f"--slice-rows: {int(value)} is not a row count" in capsys.readouterr().err
    monkeypatch.setenv("MLVQ_SLICE_ROWS", value)
    with pytest.raises(SystemExit):
        parse([])
    assert f"MLVQ_SLICE_ROWS: {int(value)} is not a row count" in capsys.readouterr().err
    monkeypatch.delenv("MLVQ_SLICE_ROWS")
    assert from_args(parse(["--slice-rows", "4096"])).slice_rows == 4096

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

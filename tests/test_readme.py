"""The README is a quick start that keeps its promises: the two commands as they are, a length
of a screen or two, radians said where coordinates first appear, the container images test.sh
builds and how to leave them out, the synthetic material's seed that of the figures, several
machines described, and every link to a file or heading that exists."""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def test_the_two_commands_are_there_as_they_are():
    assert "bash scripts/setup.sh && .venv/bin/mlvq serve" in README
    assert "bash scripts/test.sh" in README


def test_it_is_a_quick_start():
    """It was 658 lines, mostly benchmark history (now in docs/benchmarks.md)."""
    assert len(README.splitlines()) <= 200
    for section in ("## The two commands", "## The first request", "## A material from your own BTF",
                    "## Serving on several machines", "## The tables that matter"):
        assert section in README


def test_radians_are_said_where_coordinates_first_appear():
    first = README.index("theta_i")
    assert "radians" in README[first:first + 300]


def test_it_says_which_images_test_sh_builds_and_how_to_leave_them_out():
    for image in ("mlvq:pocl", "mlvq:nvidia", "mlvq:nginx"):
        assert image in README
    assert 'bash scripts/test.sh -m "not container"' in README


def test_the_synthetic_material_is_the_one_of_the_figures():
    """`mlvq synth` as the README runs it makes bench rd's material (kind, size, seed): the
    figures it quotes were measured on it."""
    from mlvq.bench.rate_distortion import KIND, SEED, SIZE
    from mlvq.encoder.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    commands = re.findall(r"`(mlvq synth [^`]*)`", README)
    assert commands
    for command in commands:
        args = parser.parse_args(shlex.split(command)[1:])
        assert (args.kind, args.size, args.seed) == (KIND, SIZE, SEED), command


def test_several_machines_with_one_client():
    section = README[README.index("## Serving on several machines"):]
    assert "mlvq serve --host 0.0.0.0" in section and "Client([" in section


@pytest.mark.parametrize("doc", ["README.md", "docs/guide.md", "docs/benchmarks.md"])
def test_links_reach_files_and_headings(doc):
    path = ROOT / doc
    for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
        if target.startswith(("http://", "https://")):
            continue
        file, _, anchor = target.partition("#")
        linked = (path.parent / file).resolve() if file else path
        assert linked.exists(), f"{doc}: {target}"
        if anchor and linked.suffix == ".md":
            assert anchor in anchors(linked.read_text()), f"{doc}: {target}"


def anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens, -1, -2...
    after a repeat."""
    seen: dict[str, int] = {}
    out = set()
    for heading in re.findall(r"^#+ (.+)$", markdown, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out

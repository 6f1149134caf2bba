"""What every benchmark does with its result: write the JSON, and run as `python -m`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable


def write_json(result: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")


def run_standalone(prog: str, doc: str | None,
                   add_arguments: Callable[[argparse.ArgumentParser], None],
                   main: Callable[[argparse.Namespace], int]) -> None:
    parser = argparse.ArgumentParser(prog=prog, description=doc)
    add_arguments(parser)
    raise SystemExit(main(parser.parse_args()))

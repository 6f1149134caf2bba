"""The model repository: material sets read from files (start-up, `--model-repository`) or
uploads, registered in the `MaterialRegistry`, and the v2 repository index."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

from mlvq.btfbase import is_btfbase_folder
from mlvq.errors import MLVQFormatError
from mlvq.materialset import ArchiveLimitError, ArchiveLimits, MaterialSet
from mlvq.service.errors import BadRequest, NotFound, TooLarge
from mlvq.service.registry import MaterialRegistry, check_name
from mlvq.service.worker import LoadedSet

logger = logging.getLogger(__name__)


class ModelRepository:
    """Loads one set at a time, each read held to the host-memory budget left by the sets
    already loaded (a replaced set counts until it is gone); answers name files, never the
    folders they are in."""

    def __init__(self, registry: MaterialRegistry, folder: str | None, host_memory_bytes: int):
        self.registry = registry
        self.folder = folder
        self.host_memory_bytes = host_memory_bytes
        self._lock = threading.Lock()

    def load_file(self, path: Path, name: str | None = None) -> LoadedSet:
        if not (path.is_file() or is_btfbase_folder(path)):
            raise NotFound(f"material file {path.name!r} does not exist")
        return self._load(path, path.name, name or path.stem, path)

    def load_bytes(self, name: str, data: bytes) -> LoadedSet:
        return self._load(data, f"uploaded material set {name!r}", name, "(uploaded)")

    def _load(self, source: Path | bytes, what: str, name: str, origin: Path | str) -> LoadedSet:
        with self._lock:
            left = max(0, self.host_memory_bytes - sum(s.mset.nbytes for s in self.registry.sets()))
            try:
                mset = MaterialSet.read(source, ArchiveLimits(max_bytes=left), name=what)
            except ArchiveLimitError as exc:
                budget = f" (host memory left for material sets: {left} of " \
                    f"{self.host_memory_bytes} bytes, --host-memory-bytes)" \
                    if exc.limit == "max_bytes" else ""
                raise TooLarge(_named(what, exc) + budget) from None
            except MLVQFormatError as exc:
                raise BadRequest(_named(what, exc)) from None
            return self.registry.register(name, mset, str(origin))

    def load(self, name: str) -> LoadedSet:
        """Load NAME.mlvq from the repository folder; a loaded name is reloaded from its file."""
        check_name(name, "model")
        if self.folder:
            path = Path(self.folder) / f"{name}.mlvq"
            if path.is_file():
                return self.load_file(path, name)
        lset = self.registry.find(name)
        if lset is not None and (Path(lset.source).is_file() or is_btfbase_folder(lset.source)):
            return self.load_file(Path(lset.source), lset.name)
        where = "in the model repository" if self.folder else \
            "(no --model-repository is configured; upload the file as parameter \"file:...\")"
        raise NotFound(f"no material set {name!r} {where}")

    def index(self, ready_only: bool = False) -> list[dict[str, str]]:
        """v2 repository index: every material served (READY) and, unless `ready_only`, every
        file of the folder not loaded (UNAVAILABLE)."""
        entries = {m["name"]: {"name": m["name"], "version": "1", "state": "READY", "reason": ""}
                   for m in self.registry.materials()}
        if not ready_only and self.folder and Path(self.folder).is_dir():
            loaded = self.registry.names()
            for path in sorted(Path(self.folder).glob("*.mlvq")):
                if path.stem not in loaded:
                    entries[path.stem] = {"name": path.stem, "version": "1",
                                          "state": "UNAVAILABLE", "reason": "unloaded"}
        return list(entries.values())


def _named(what: str, exc: MLVQFormatError) -> str:
    """The error prefixed with the file it is about, once."""
    return str(exc) if exc.member == what else f"{what}: {exc}"

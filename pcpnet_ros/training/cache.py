"""What both tasks' caches share: a source's spec as a cache key sees it, an entry's folder
name, and the temporary folder an entry is built in, renamed into place only when complete."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

__all__ = ["building", "canonical_spec", "entry_name"]


def canonical_spec(spec: str) -> str:
    """A spec as the cache key sees it: simulated drives as given, paths absolute."""
    return spec if spec.partition(":")[0] == "sim" else str(Path(spec).resolve())


def entry_name(identity: dict[str, object]) -> str:
    """Folder name of the cache entry of `identity` (plain values): a hash of it."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:20]


@contextlib.contextmanager
def building(folder: Path) -> Iterator[Path]:
    """A temporary folder beside the cache entry `folder` to build it in: renamed into place when
    the block ends without error (kept as is where another process built it meanwhile), removed
    in any case. The entry is complete once its source.json exists."""
    temporary = folder.with_name(f"{folder.name}.tmp-{os.getpid()}")
    shutil.rmtree(temporary, ignore_errors=True)
    temporary.mkdir(parents=True)
    try:
        yield temporary
        try:
            temporary.replace(folder)
        except OSError:  # another process built it meanwhile
            if not (folder / "source.json").is_file():
                raise
    finally:
        shutil.rmtree(temporary, ignore_errors=True)

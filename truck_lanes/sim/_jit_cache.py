"""Keep numba's on-disk kernel cache consistent with the simulator sources."""

from __future__ import annotations

import hashlib
from pathlib import Path

_HERE = Path(__file__).parent


def sources_digest() -> str:
    """Hash of every simulator source file."""
    h = hashlib.sha256()
    for path in sorted(_HERE.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def invalidate_stale_cache() -> None:
    """Delete numba's cache files next to the sources if any source changed since."""
    cache = _HERE / "__pycache__"
    stamp = cache / "numba_sources.sha256"
    digest = sources_digest()
    try:
        if stamp.exists() and stamp.read_text() == digest:
            return
        for pattern in ("*.nbi", "*.nbc"):
            for f in cache.glob(pattern):
                f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        # A read-only install: numba then caches elsewhere or compiles in memory.
        pass

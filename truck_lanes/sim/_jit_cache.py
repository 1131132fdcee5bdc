"""Keep numba's on-disk kernel cache consistent with the simulator sources.

numba's cache only notices edits to the file that defines a kernel, not to the files of the
functions it calls, and the kernels load it at their first call. So before the first
simulator is built, :func:`ensure_fresh_cache` drops the cache when any simulator source
changed since it was written, and says so in one line.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

_HERE = Path(__file__).parent
_LOG = logging.getLogger("truck_lanes.sim")
_checked = False


def sources_digest() -> str:
    """Hash of every simulator source file."""
    h = hashlib.sha256()
    for path in sorted(_HERE.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def invalidate_stale_cache() -> bool:
    """Delete numba's cache files next to the sources if any source changed since.

    Returns:
        Whether the kernels will be compiled afresh (a stale or missing cache).
    """
    cache = _HERE / "__pycache__"
    stamp = cache / "numba_sources.sha256"
    digest = sources_digest()
    try:
        if stamp.exists() and stamp.read_text() == digest:
            return False
        for pattern in ("*.nbi", "*.nbc"):
            for f in cache.glob(pattern):
                f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        # A read-only install: numba then caches elsewhere or compiles in memory.
        return False
    return True


def ensure_fresh_cache() -> None:
    """Check the cache once per process (the first :class:`BatchedSim` calls this)."""
    global _checked
    if _checked:
        return
    _checked = True
    if invalidate_stale_cache():
        _LOG.warning(
            "truck_lanes.sim: the simulator sources changed since numba cached its kernels; "
            "compiling them afresh (once, about a minute)"
        )

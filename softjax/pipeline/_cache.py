"""Content-addressed stage results of the reproduce pipeline (gzip-compressed pickles under ``DIR/.cache``)."""

from __future__ import annotations

import gzip
import hashlib
import json
import pickle
import time
from pathlib import Path

__all__ = ["StageCache", "source_hash"]

#: the source trees whose code is part of every stage's cache key
_SOURCE_PACKAGES = (Path(__file__).resolve().parents[1], Path(__file__).resolve().parents[2] / "identification")


def source_hash() -> str:
    """Hash of the softjax and identification sources (every ``*.py``, subpackages included, by relative path)."""
    h = hashlib.sha256()
    for pkg in _SOURCE_PACKAGES:
        for p in sorted(pkg.rglob("*.py"), key=lambda p: p.relative_to(pkg).as_posix()):
            h.update(p.relative_to(pkg).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


class StageCache:
    """Content-addressed stage results: ``run(name, settings, fn, deps)`` returns the cached result of fn()."""

    def __init__(self, directory: Path, base: str):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.base = base
        self.keys: dict = {}
        self.timings: dict = {}
        self.cached: dict = {}
        self._inner = 0.0  # seconds spent in stages run inside the current one (not counted twice)

    def key(self, name, settings, deps=()):
        h = hashlib.sha256(json.dumps([self.base, name, settings, [self.keys[d] for d in deps]], sort_keys=True,
                                      default=str).encode())
        return h.hexdigest()[:20]

    def run(self, name, settings, fn, deps=(), valid=None):
        """``valid(res)``: a cached result that fails it (e.g. a file it names was removed) is recomputed."""
        k = self.key(name, settings, deps)
        self.keys[name] = k
        path = self.dir / f"{name}-{k}.pkl.gz"
        t = time.perf_counter()
        if path.exists():
            try:
                with gzip.open(path, "rb") as f:
                    res, seconds = pickle.load(f)
                if valid is None or valid(res):
                    self.timings[name] = seconds  # the time the stage took when it was computed
                    self.cached[name] = True
                    print(f"[{time.strftime('%H:%M:%S')}] {name}: cached ({path.name})", flush=True)
                    return res
            except Exception:  # noqa: BLE001 — a truncated file from a killed run: recompute
                path.unlink(missing_ok=True)
        print(f"[{time.strftime('%H:%M:%S')}] {name} ...", flush=True)
        outer, self._inner = self._inner, 0.0
        try:
            res = fn()
        finally:
            elapsed = time.perf_counter() - t
            seconds = elapsed - self._inner  # a stage run inside fn() reports its own time
            self._inner = outer + elapsed
        tmp = path.with_suffix(".tmp")
        with gzip.open(tmp, "wb", compresslevel=1) as f:  # results are mostly float arrays: ~2x smaller
            pickle.dump((res, seconds), f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)  # atomic: a killed run leaves no half-written result
        self.timings[name] = seconds
        self.cached[name] = False
        print(f"  {name}: {self.timings[name]:.1f} s", flush=True)
        return res


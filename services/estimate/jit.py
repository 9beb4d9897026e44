"""The one numba decorator of the estimation core, and a cache that stays the same size.

``@kernel`` compiles a function in nopython mode with the options every filter uses. Only the
entry points called from Python (``@kernel(entry="<variant>")``: a variant's ``update`` and
``run``) and the driver's functions every variant shares (``@kernel(shared=True)``, compiled once
for the driver's own records, :func:`.driver.compile_shared`) are cached on disk; everything else
is compiled into them, so a warm start loads a handful of files and compiles nothing, and a cold
one compiles the shared driver once for all the variants (a lock file: the estimators of a
``triax up`` start together, and one compiles it while the others wait for its files).

Why not numba's own ``cache=True``: numba keys a cached closure by pickling its cell contents,
and a captured ``Dispatcher`` pickles with a per-process UUID, so every process wrote a new
entry for the closure-built kernels (the cache had grown to 933 files); and numba stamps a cached
function with its own file only, so a change in a function it inlines from another file left the
cache stale. Here the key names captured dispatchers by module and qualified name, the stamp is
a hash of every kernel source file of this package (any change invalidates every entry, and the
files of the stale entries are reused), and an entry point's file name carries its variant.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import warnings
from functools import lru_cache
from pathlib import Path

from numba import njit
from numba.core import caching, types
from numba.core.dispatcher import Dispatcher
from numba.core.errors import NumbaExperimentalFeatureWarning
from numba.core.imputils import lower_cast

log = logging.getLogger("triax.estimate.jit")

#: Only fastmath flags that keep NaN/inf semantics: with "nnan"/"ninf", or even "nsz" together
#: with "reassoc", LLVM folds the input checks (isfinite of a sum) away.
OPTIONS = {
    "nogil": True,
    "error_model": "numpy",
    "boundscheck": False,
    "fastmath": {"arcp", "contract", "afn"},
}

_PACKAGE = Path(__file__).resolve().parent
#: Files of this package that no kernel is compiled from: changing them keeps the cache.
_NOT_KERNELS = {"__init__.py", "bench.py", "cli.py", "service.py"}

# Every record of a variant starts with the driver's fields (driver.DRIVER_STATE, DRIVER_WORK, the
# CommonParams), so the driver's shared functions, compiled for those prefixes alone, take every
# variant's records by numba's width subtyping of records (the same names, types and offsets):
# correct by construction, and worth no warning. numba types such a call but has no lowering for
# it; the record is a pointer to its bytes, and its prefix the same pointer.
warnings.filterwarnings("ignore", message=r".*has been considered a subtype of.*",
                        category=NumbaExperimentalFeatureWarning)


@lower_cast(types.Record, types.Record)
def _record_as_prefix(context, builder, fromty, toty, val):
    return builder.bitcast(val, context.get_value_type(toty))


def kernel_sources() -> list[Path]:
    """The source files the compiled kernels come from: every ``.py`` file of this package but
    the service, its command line, the benchmark and the peers."""
    return sorted(p for p in _PACKAGE.rglob("*.py")
                  if p.name not in _NOT_KERNELS and "peers" not in p.relative_to(_PACKAGE).parts)


@lru_cache(maxsize=1)
def source_stamp() -> str:
    """SHA-256 over :func:`kernel_sources` (paths and contents)."""
    h = hashlib.sha256()
    for path in kernel_sources():
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _package_stamped(base):
    class Locator(base):
        def get_source_stamp(self):
            return source_stamp()

    Locator.__name__ = f"Package{base.__name__}"
    return Locator


class _Impl(caching.CompileResultCacheImpl):
    _locator_classes = [
        _package_stamped(caching.UserProvidedCacheLocator),
        _package_stamped(caching.InTreeCacheLocator),
        _package_stamped(caching.UserWideCacheLocator),
    ]


def _describe(obj) -> str:
    """A process-independent description of a closure cell (a captured dispatcher by its name
    and, recursively, by what it captures)."""
    if isinstance(obj, Dispatcher):
        f = obj.py_func
        inner = ",".join(_describe(c.cell_contents) for c in f.__closure__ or ())
        return f"dispatcher:{f.__module__}.{f.__qualname__}({inner})"
    return f"{type(obj).__module__}.{type(obj).__qualname__}:{obj!r}"


class _Cache(caching.FunctionCache):
    _impl_class = _Impl

    def _index_key(self, sig, codegen):
        code = self._py_func.__code__.co_code
        cells = self._py_func.__closure__ or ()
        described = "|".join(_describe(c.cell_contents) for c in cells).encode()
        return (sig, codegen.magic_tuple(),
                (hashlib.sha256(code).hexdigest(), hashlib.sha256(described).hexdigest()))


def kernel(fn=None, *, inline: bool = False, entry: str | None = None, shared: bool = False):
    """Compile ``fn`` with :data:`OPTIONS`. ``inline``: inlined into its callers at the IR level
    (small helpers returning tuples). ``entry``: an entry point called from Python, cached on disk
    under a file name that carries ``entry`` (the variant's name). ``shared``: a driver function
    every variant calls, cached on disk under its own name."""

    def wrap(f):
        opts = dict(OPTIONS)
        if inline:
            opts["inline"] = "always"
        if entry is not None:
            f.__qualname__ = f"{entry}.{f.__name__}"
        d = njit(**opts)(f)
        if entry is not None or shared:
            try:
                d._cache = _Cache(d.py_func)
            except Exception as exc:  # noqa: BLE001 — a numba without these internals
                log.debug("falling back to numba's cache for %s: %r", f.__qualname__, exc)
                d.enable_caching()
        return d

    return wrap(fn) if fn is not None else wrap


def is_cached(dispatcher, sig) -> bool | None:
    """Whether the disk cache holds ``dispatcher`` compiled for ``sig`` with the current sources
    (None: cannot tell)."""
    cache = getattr(dispatcher, "_cache", None)
    if not isinstance(cache, _Cache):
        return None
    try:
        key = cache._index_key(sig, dispatcher.targetctx.codegen())
        return key in cache._cache_file._load_index()
    except Exception:  # noqa: BLE001 — another numba's internals
        return None


def cache_dir(dispatcher) -> Path | None:
    """The folder ``dispatcher``'s compiled code is cached in."""
    cache = getattr(dispatcher, "_cache", None)
    path = getattr(cache, "cache_path", None)
    return Path(path) if path else None


@contextlib.contextmanager
def compile_lock(dispatcher, name: str):
    """Held while compiling what several processes would otherwise compile at once (the
    estimators of one ``triax up``): the first compiles and saves, the others wait and load.
    An advisory lock on a file in the cache folder; released by the kernel if the holder dies.
    Yields whether it had to wait."""
    folder = cache_dir(dispatcher)
    try:
        import fcntl

        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / f"{name}.lock", os.O_RDWR | os.O_CREAT, 0o666)
    except (ImportError, OSError, AttributeError):  # no lock: at worst compiled twice
        yield False
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            waited = False
        except BlockingIOError:
            fcntl.flock(fd, fcntl.LOCK_EX)
            waited = True
        yield waited
    finally:
        os.close(fd)

"""The one numba decorator of the estimation core, and a cache that stays the same size.

``@kernel`` compiles a function in nopython mode with the options every filter uses. Only the
entry points called from Python (``@kernel(entry="<variant>")``: a variant's ``step``, ``run``,
``output``) are cached on disk; everything they call is compiled into them, so a warm start loads
a handful of files and compiles nothing.

Why not numba's own ``cache=True``: numba keys a cached closure by pickling its cell contents,
and a captured ``Dispatcher`` pickles with a per-process UUID, so every process wrote a new
entry for the closure-built kernels (the cache had grown to 933 files); and numba stamps a cached
function with its own file only, so a change in a function it inlines from another file left the
cache stale. Here the key names captured dispatchers by module and qualified name, the stamp is
a hash of every kernel source file of this package (any change invalidates every entry, and the
files of the stale entries are reused), and an entry point's file name carries its variant.
"""

from __future__ import annotations

import hashlib
import logging
import warnings
from functools import lru_cache
from pathlib import Path

from numba import njit
from numba.core import caching
from numba.core.dispatcher import Dispatcher
from numba.core.errors import NumbaExperimentalFeatureWarning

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

# Every state record starts with the driver's fields (kernels.DRIVER_STATE), so a driver function
# compiled for one variant's record serves another's by numba's record subtyping (the same
# offsets): correct by construction, and worth no warning.
warnings.filterwarnings("ignore", message=r".*has been considered a subtype of.*",
                        category=NumbaExperimentalFeatureWarning)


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


def kernel(fn=None, *, inline: bool = False, entry: str | None = None):
    """Compile ``fn`` with :data:`OPTIONS`. ``inline``: inlined into its callers at the IR level
    (small helpers returning tuples). ``entry``: an entry point called from Python, cached on disk
    under a file name that carries ``entry`` (the variant's name)."""

    def wrap(f):
        opts = dict(OPTIONS)
        if inline:
            opts["inline"] = "always"
        if entry is not None:
            f.__qualname__ = f"{entry}.{f.__name__}"
        d = njit(**opts)(f)
        if entry is not None:
            try:
                d._cache = _Cache(d.py_func)
            except Exception as exc:  # noqa: BLE001 — a numba without these internals
                log.debug("falling back to numba's cache for %s: %r", f.__qualname__, exc)
                d.enable_caching()
        return d

    return wrap(fn) if fn is not None else wrap

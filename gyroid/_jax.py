"""JAX set-up shared by every numerical module: float64, a persistent compile cache and a cache of traced
programs.

Importing this module is the one place gyroid touches JAX configuration. The compile cache
lives in ``$GYROID_JAX_CACHE`` (default ``~/.cache/gyroid/jax``), so a second CLI run does not
pay for XLA compilation again; the traced programs of the solver and the report functions
(`traced_once`) in its ``traced/`` folder, so that it does not trace them again either. Set
``GYROID_JAX_CACHE=off`` to disable both.
"""

import contextlib
import os

import jax

jax.config.update("jax_enable_x64", True)

_cache = os.environ.get("GYROID_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "gyroid", "jax"))
TRACED_DIR = None
"""Where `traced_once` keeps serialised programs (None: off, as the compile cache)."""
if _cache.lower() != "off":
    try:
        os.makedirs(_cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", _cache)
        # every program, however quick to compile: a fresh process otherwise recompiles dozens of small ones
        # (`gyroid lut`: 77 programs under 50 ms, 0.7 s in all, before this was 0)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        TRACED_DIR = os.path.join(_cache, "traced")
    except OSError:  # read-only home: run without the cache
        pass

import jax.numpy as jnp  # noqa: E402

__all__ = ["jax", "jnp", "on_device", "status_code", "solver_status", "traced_once"]


def on_device(x):
    """`x` (a numpy array, a scalar, or already a JAX array or tracer, returned as it is) as a JAX array, copied
    to the device without compiling anything. JAX 0.10's `jnp.asarray` of a numpy array outside a trace runs a
    ``stage`` program compiled for each new shape (11 ms each, 7 ms with the compile cache; 56 of them in one
    `gyroid lut`); `jax.device_put` only copies. Inside traced code the two are the same."""
    import numpy as np

    if isinstance(x, jax.Array):
        return x
    if isinstance(x, tuple) and hasattr(x, "_fields"):      # a NamedTuple of arrays (`gyroid.semiseparable.Whitener`)
        return type(x)(*(on_device(v) for v in x))
    return jax.device_put(np.asarray(x))


TRACED_PACKAGES = ("jax", "jaxlib", "optimistix", "lineax", "equinox")
"""The packages whose code a traced program holds: their versions are part of its key (`_fingerprint`)."""


def _fingerprint() -> str:
    """What a traced program depends on besides its arguments: the versions of `TRACED_PACKAGES` and gyroid's
    own source."""
    import hashlib
    from importlib.metadata import PackageNotFoundError, version
    from pathlib import Path

    def installed(name):
        try:
            return version(name)
        except PackageNotFoundError:
            return "-"

    h = hashlib.sha256(" ".join(f"{n}={installed(n)}" for n in TRACED_PACKAGES).encode())
    for path in sorted(Path(__file__).parent.rglob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()


def _static_repr(v) -> str:
    """A repr of a static argument that is the same in every process (a function by its qualified name)."""
    if callable(v):
        return f"{v.__module__}.{v.__qualname__}"
    if isinstance(v, tuple):
        return "(" + ",".join(_static_repr(x) for x in v) + ")"
    return repr(v)


def _aval_key(x) -> str:
    """What a traced program depends on of an argument: its shape, dtype and weak type. Read off a concrete
    numpy or JAX array directly (0.4 µs, against 4–5 µs for ``str(jax.typeof(x))``, a dozen leaves a call)."""
    import numpy as np

    if type(x) is np.ndarray:
        return f"{x.dtype.str}{x.shape}"
    if isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer):
        return f"{x.dtype.str}{x.shape}{'w' if x.weak_type else ''}"
    return str(jax.typeof(x))


def traced_once(fn):
    """Decorator for a jitted function called with static keyword arguments: each (static arguments, argument
    shapes and dtypes) is traced once per installation, not once per process. The traced program is
    serialised by `jax.export` into `TRACED_DIR` (keyed by the function, its static arguments, the arguments'
    shapes and dtypes, the versions of JAX and the solver libraries, and gyroid's source) and a later process loads it and calls it through
    the compile cache: the same StableHLO, so the same compiled code and the same numbers. Tracing
    optimistix's Dogleg took 0.14–0.42 s per basis width, three per `gyroid lut`. Outputs must be arrays (an
    optimistix status as its integer code). Anything that fails on the way (a read-only folder, a program
    JAX cannot serialise) falls back to the plain call."""
    import functools

    loaded = {}

    @functools.wraps(fn)
    def call(*args, **static):
        if TRACED_DIR is None:
            return fn(*args, **static)
        leaves, tree = jax.tree_util.tree_flatten(args)
        key = (tuple(sorted((k, _static_repr(v)) for k, v in static.items())), str(tree),
               tuple(_aval_key(x) for x in leaves))
        prog = loaded.get(key)
        if prog is None:
            prog = loaded[key] = _load_or_export(fn, static, args, key)
        return prog(*args) if prog is not False else fn(*args, **static)

    call.forget = loaded.clear          # what a fresh process starts with (tests)
    return call


def _load_or_export(fn, static, args, key):
    """`traced_once`'s program for one key: deserialised from `TRACED_DIR`, else exported and written there
    (atomically); False where that fails."""
    import functools
    import hashlib
    import re

    from jax import export

    global _FINGERPRINT
    try:
        if _FINGERPRINT is None:
            _FINGERPRINT = _fingerprint()
        name = f"{fn.__module__}.{getattr(fn, '__qualname__', fn.__name__)}"
        digest = hashlib.sha256(repr((name, key, _FINGERPRINT)).encode()).hexdigest()[:32]
        path = os.path.join(TRACED_DIR, f"{name}-{digest}.jaxexport")
        if os.path.exists(path):
            with open(path, "rb") as f:
                exp = export.deserialize(bytearray(f.read()))
            with contextlib.suppress(OSError):
                os.utime(path)          # used: kept by `_prune`
        else:
            target = jax.jit(functools.partial(fn, **static))
            checks = []
            for _ in range(8):      # gyroid's own machine only: the LAPACK custom calls need no stability promise
                try:
                    exp = export.export(target, disabled_checks=checks)(*args)
                    break
                except ValueError as e:
                    names = set(re.findall(r"custom_call @([A-Za-z0-9_]+)", str(e)))
                    if not names:
                        raise
                    checks += [export.DisabledSafetyCheck.custom_call(n) for n in sorted(names)]
            else:
                return False
            os.makedirs(TRACED_DIR, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp"
            with open(tmp, "wb") as f:
                f.write(exp.serialize())
            os.replace(tmp, path)
            _prune(TRACED_DIR)
        return jax.jit(exp.call)
    except Exception:           # noqa: BLE001 - a cache: never the reason a fit fails
        return False


_FINGERPRINT = None

TRACED_UNUSED_DAYS = 30
"""A traced program not loaded for this many days is deleted when a new one is written (`_prune`): programs of
an older gyroid, JAX or solver library are never loaded again, and would otherwise pile up."""


def _prune(folder: str, days: float = TRACED_UNUSED_DAYS) -> None:
    """Delete the traced programs in `folder` not used (loaded or written) for `days` days."""
    import time

    old = time.time() - days * 86400.0
    with contextlib.suppress(OSError):
        for entry in os.scandir(folder):
            if entry.name.endswith(".jaxexport") and entry.stat().st_mtime < old:
                with contextlib.suppress(OSError):
                    os.remove(entry.path)


def status_code(result):
    """An `optimistix.RESULTS` item (inside a trace) as its integer code: what a `traced_once` function returns."""
    return jax.tree_util.tree_leaves(result)[0]


def solver_status(code):
    """The `optimistix.RESULTS` item of an integer code from `status_code`."""
    import optimistix as optx

    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(optx.RESULTS.successful), [code])

"""JAX set-up shared by every numerical module: float64 and a persistent compile cache.

Importing this module is the one place gyroid touches JAX configuration. The compile cache
lives in ``$GYROID_JAX_CACHE`` (default ``~/.cache/gyroid/jax``), so a second CLI run does not
pay for XLA compilation again. Set ``GYROID_JAX_CACHE=off`` to disable it.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)

_cache = os.environ.get("GYROID_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "gyroid", "jax"))
if _cache.lower() != "off":
    try:
        os.makedirs(_cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", _cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.05)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except OSError:  # read-only home: run without the cache
        pass

import jax.numpy as jnp  # noqa: E402

__all__ = ["jax", "jnp", "one_blas_thread", "on_one_blas_thread"]

_blas = None


def one_blas_thread():
    """A context in which numpy's and scipy's BLAS run on one thread. gyroid's dense matrices are small
    (the plateau means' (2N, 2N) covariance): a multi-threaded BLAS only contends with XLA's threads, which
    made a 164 × 164 Cholesky 10× slower (bench/RESULTS.md). The libraries are looked up once (a fresh
    `threadpoolctl.threadpool_limits` scans them on every call, 2 ms once JAX is loaded)."""
    global _blas
    if _blas is None:
        from threadpoolctl import ThreadpoolController

        _blas = ThreadpoolController()
    return _blas.limit(limits=1, user_api="blas")


def on_one_blas_thread(fn):
    """Decorator: run `fn` inside `one_blas_thread`. On a loaded machine (the test suite's two workers, a second
    job) a multi-threaded BLAS spin-waits for a busy core: a 164 × 164 Cholesky took 140 ms instead of 0.2 ms
    (the REML's likelihood-ratio tests, which ran outside the limit)."""
    import functools

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)

    return wrapped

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

__all__ = ["jax", "jnp"]

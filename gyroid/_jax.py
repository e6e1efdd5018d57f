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
        # every program, however quick to compile: a fresh process otherwise recompiles dozens of small ones
        # (`gyroid lut`: 77 programs under 50 ms, 0.7 s in all, before this was 0)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except OSError:  # read-only home: run without the cache
        pass

import jax.numpy as jnp  # noqa: E402

__all__ = ["jax", "jnp", "on_device"]


def on_device(x):
    """`x` (a numpy array, a scalar, or already a JAX array or tracer, returned as it is) as a JAX array, copied
    to the device without compiling anything. JAX 0.10's `jnp.asarray` of a numpy array outside a trace runs a
    ``stage`` program compiled for each new shape (11 ms each, 7 ms with the compile cache; 56 of them in one
    `gyroid lut`); `jax.device_put` only copies. Inside traced code the two are the same."""
    import numpy as np

    if isinstance(x, jax.Array):
        return x
    return jax.device_put(np.asarray(x))

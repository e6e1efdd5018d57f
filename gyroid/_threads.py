"""Thread limits for numpy's and scipy's BLAS (no JAX here: the log reduction uses them without loading it).

On a loaded machine a multi-threaded OpenBLAS spin-waits for a busy core: a 164 × 164 Cholesky took 140 ms
instead of 0.2 ms beside a second busy process, and the small products of the plateau reduction, run beside
the threads that parse the next CSV blocks, doubled its CPU time (bench/RESULTS.md).
"""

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

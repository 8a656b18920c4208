"""Every notebook in notebooks/ executes top to bottom at small size (JAXMDRL_SMALL=1).

The kernels use the suite's persistent compilation cache (tests/conftest.py), so a rerun
reuses the programs a notebook compiled before instead of compiling them again."""

import glob
import os

import jax
import nbclient
import nbformat
import pytest

# notebooks compiled with XLA's full optimisation, like the test file they share programs with
# (the others follow tests/conftest.py's ``xla_effort``: discrepancy.ipynb measured 20 s
# optimised, 42 s with the optimisations off)
XLA_OPTIMIZED = {"discrepancy.ipynb"}
NOTEBOOKS = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "notebooks", "*.ipynb")))


def _kernel_env(name: str, fast_compile: bool):
    # the suite's key-reuse checker in the kernels too (tests/conftest.py); it is also part of
    # what jit traces, so without it a kernel's programs miss the cache entries of the tests'
    fast = fast_compile and name not in XLA_OPTIMIZED
    env = dict(os.environ, JAXMDRL_SMALL="1",
               JAX_DEBUG_KEY_REUSE=str(bool(jax.config.jax_debug_key_reuse)).lower(),
               JAX_DISABLE_MOST_OPTIMIZATIONS=str(int(fast)))
    cache = jax.config.jax_compilation_cache_dir
    if cache:  # read by jax in the kernel at import (JAX_<FLAG NAME> environment variables)
        env.update(JAX_COMPILATION_CACHE_DIR=cache,
                   JAX_COMPILATION_CACHE_MAX_SIZE=str(jax.config.jax_compilation_cache_max_size),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=str(
                       jax.config.jax_persistent_cache_min_compile_time_secs),
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=str(
                       jax.config.jax_persistent_cache_min_entry_size_bytes))
    return env


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[os.path.basename(p) for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, xla_effort):
    nb = nbformat.read(path, as_version=4)
    os.environ["JAXMDRL_SMALL"] = "1"
    client = nbclient.NotebookClient(
        nb, timeout=900, kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute(env=_kernel_env(os.path.basename(path), xla_effort))
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors

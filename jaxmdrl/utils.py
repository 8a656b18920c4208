"""Small shared helpers: the one pytree-dataclass helper, errors, files, devices.

Every state and config object in the package is a frozen pytree dataclass
(``dataclass`` below); static fields (sizes, variants) are declared with
``static_field()`` so changing them recompiles and traced fields never do.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import platform
import tempfile
import warnings
import zipfile
from typing import Any

import jax
import numpy as np
from flax import serialization

def field(pytree_node: bool = True, **kwargs: Any):
    """A dataclass field; ``pytree_node=False`` makes it static (hashed, never traced)."""
    metadata = dict(kwargs.pop("metadata", None) or {}, pytree_node=pytree_node)
    return dataclasses.field(metadata=metadata, **kwargs)


def static_field(**kwargs: Any):
    """A dataclass field that is part of the static (hashed) config, not a traced leaf."""
    return field(pytree_node=False, **kwargs)


def dataclass(cls=None, **kwargs: Any):
    """A frozen dataclass registered as a pytree whose structure includes its class.

    Leaves are the fields declared with ``pytree_node=True`` (the default), the static
    part is the class and the values of the ``static_field`` fields; ``obj.replace(**kw)``
    returns a changed copy; ``flax.serialization`` saves and restores the leaves.

    Why not ``flax.struct.dataclass``, which this replaced (2026-12-20): it registers with
    ``jax.tree_util.register_dataclass``, and in jaxlib 0.10.2 the tree structures of two
    such classes with the same field names and static values compare *equal*
    (``tree_structure(SquaredExpARD(..)) == tree_structure(Matern52ARD(..))`` was True),
    while their hashes differ. ``jit``'s cache finds entries by hash and then trusts that
    equality, so when two structures happened to share a hash bucket, a function jitted for
    one kernel ran the program compiled for the other: the Matern log likelihood came back
    as the squared-exponential one, now and then (the "flaky" Matern test of sessions 8-14,
    ``tests/test_x64_subset.py``). Structures registered with
    ``register_pytree_with_keys`` compare their classes, so each class here gets its own.
    """
    if cls is None:
        return functools.partial(dataclass, **kwargs)
    if "_jaxmdrl_pytree" in cls.__dict__:
        return cls
    kwargs.setdefault("frozen", True)
    cls = dataclasses.dataclass(cls, **kwargs)
    fields = dataclasses.fields(cls)
    data = tuple(f.name for f in fields if f.metadata.get("pytree_node", True))
    meta = tuple(f.name for f in fields if not f.metadata.get("pytree_node", True))
    keys = tuple(jax.tree_util.GetAttrKey(n) for n in data)

    def flatten(obj):
        return [getattr(obj, n) for n in data], tuple(getattr(obj, n) for n in meta)

    def flatten_with_keys(obj):
        leaves, aux = flatten(obj)
        return list(zip(keys, leaves)), aux

    def unflatten(aux, children):
        # no __init__: rebuilding from leaves (tracers, None, objects) must not re-validate
        obj = object.__new__(cls)
        for n, v in zip(data, children):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux):
            object.__setattr__(obj, n, v)
        return obj

    def to_state_dict(obj):
        return {n: serialization.to_state_dict(getattr(obj, n)) for n in data}

    def from_state_dict(obj, state):
        state = dict(state)
        missing = [n for n in data if n not in state]
        if missing:
            raise ValueError(f"missing field(s) {missing} restoring a {cls.__name__} "
                             f"at {serialization.current_path()!r}")
        updates = {n: serialization.from_state_dict(getattr(obj, n), state.pop(n), name=n)
                   for n in data}
        if state:
            raise ValueError(f"unknown field(s) {sorted(state)} restoring a {cls.__name__} "
                             f"at {serialization.current_path()!r}")
        return dataclasses.replace(obj, **updates)

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    serialization.register_serialization_state(cls, to_state_dict, from_state_dict)
    cls.replace = lambda self, **updates: dataclasses.replace(self, **updates)
    cls._jaxmdrl_pytree = True
    return cls


class UsageError(ValueError):
    """Bad input from a user, a file or the command line.

    Its message is one line that says what is wrong and how to fix it; the CLI prints
    it and exits with status 2.
    """


def check(condition: bool, message: str) -> None:
    """Raise :class:`UsageError` with ``message`` when ``condition`` is false."""
    if not condition:
        raise UsageError(message)


def device_description() -> str:
    """A human-readable name of the default JAX device, e.g. ``gpu: NVIDIA H100 80GB HBM3``."""
    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        cpu = platform.processor() or platform.machine()
        try:
            with open("/proc/cpuinfo") as fh:
                for line in fh:
                    if line.startswith("model name"):
                        cpu = line.split(":", 1)[1].strip()
                        break
        except OSError:
            pass
        return f"cpu: {os.cpu_count()} cores, {cpu}"
    return f"{dev.platform}: {getattr(dev, 'device_kind', str(dev))}"


def check_output(path: str | None, flag: str, kind: str = "file") -> None:
    """Refuse, before any work, an output path the command could not write at the end.

    ``kind``: "file" (a file; its folder is created), "dir" (a folder, created) or "plot" (an
    image file whose extension matplotlib can write). One line naming ``flag`` otherwise."""
    if path is None:
        return
    if kind == "dir":
        check(not os.path.isfile(path), f"{flag} {path!r} is a file; give a folder (created "
                                        "if missing)")
        folder = path
    else:
        check(not os.path.isdir(path), f"{flag} {path!r} is a folder; give a file name")
        folder = os.path.dirname(os.path.abspath(path))
        ext = os.path.splitext(path)[1].lower().lstrip(".")
        if kind == "plot" and ext:
            from matplotlib.backend_bases import FigureCanvasBase

            types = sorted(FigureCanvasBase.get_supported_filetypes())
            check(ext in types, f"{flag} {path!r}: matplotlib cannot write .{ext} images; "
                                f"use one of {', '.join('.' + t for t in types)}")
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise UsageError(f"{flag} {path!r}: cannot write in {folder!r} ({exc.strerror}); "
                         "choose a writable folder") from None


def _file_mode() -> int:
    umask = os.umask(0)   # the only way to read it; read once, at import
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _file_mode()   # what open() gives a new file (mkstemp's is 0600)


def _atomic_write(path: str, write) -> None:
    directory = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_npz_atomic(path: str, **arrays: Any) -> None:
    """Write ``arrays`` to ``path`` (an ``.npz``) atomically: a reader never sees half a file."""
    _atomic_write(path, lambda fh: np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()}))


def write_json_atomic(path: str, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically (NumPy scalars/arrays allowed)."""

    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if hasattr(o, "__array__"):
            return np.asarray(o).tolist()
        raise TypeError(f"not JSON serialisable: {type(o).__name__}")

    text = json.dumps(obj, indent=2, default=default, allow_nan=True)
    _atomic_write(path, lambda fh: fh.write(text.encode()))


def load_npz(path: str, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Load an ``.npz`` into a dict, with one-line errors for a missing file or key."""
    check(os.path.exists(path), f"file not found: {path!r} (check the path)")
    check(zipfile.is_zipfile(path), f"{path!r} is not an .npz archive (the zip of arrays "
                                    "that numpy.savez writes); check the path")
    try:
        with np.load(path, allow_pickle=False) as f:
            out = {k: f[k] for k in f.files}
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same message
        raise UsageError(f"cannot read {path!r} as an .npz file: {exc}") from None
    missing = [k for k in required if k not in out]
    check(not missing, f"{path!r} lacks array(s) {missing}; it has {sorted(out)}")
    return out


def use_compilation_cache() -> str | None:
    """Keep compiled programs between runs in ``$JAXMDRL_CACHE_DIR`` (default
    ``~/.cache/jaxmdrl/jax``), so that a program compiled once (MJX and the methods' loops
    take 10-200 s to compile on a CPU) is read back by the next run, notebook or command.
    ``JAXMDRL_CACHE_DIR=off`` turns it off; a cache folder already given to JAX (its config
    or ``JAX_COMPILATION_CACHE_DIR``) is kept. Every ``jaxmdrl`` command calls this.
    Returns the folder in use, or None."""
    where = os.environ.get("JAXMDRL_CACHE_DIR", os.path.expanduser("~/.cache/jaxmdrl/jax"))
    if where == "off" or jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    try:
        os.makedirs(where, exist_ok=True)
    except OSError:
        return None   # read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return where


def quiet_import_mjx():
    """Import ``mujoco.mjx`` without its stdout line about the optional ``warp`` backend.

    mujoco-mjx prints "Failed to import warp: ..." to stdout when NVIDIA Warp is absent
    (it is optional; jaxmdrl uses the JAX backend), which would pollute every command.
    """
    import contextlib
    import io
    import sys

    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


_UNBATCHED_DEPTH = [0]   # how many unbatched_cpu_linalg blocks are active (they nest)


def unbatched_cpu_linalg_active() -> bool:
    """Whether programs lowered now avoid batched LAPACK calls on the CPU (inside
    :func:`unbatched_cpu_linalg`)."""
    return _UNBATCHED_DEPTH[0] > 0


def warn_if_batched_cholesky_may_wedge(batch: int, n: int, what: str, hint: str = "") -> None:
    """Warn (call it at trace time) when a program that factorises ``batch`` n x n matrices
    at once is traced for a CPU outside :func:`unbatched_cpu_linalg`. jaxlib splits a
    batched Cholesky over the thread pool once the batch holds about 2e5 FLOP (n^3 / 3
    each: 44 or more 24 x 24 matrices), and that is where it wedged; below that it runs on
    one thread and cannot. ``what`` names the batch in the message (``"MJX environments"``),
    ``hint`` adds another way out. A batch that an outer ``vmap`` of the caller's adds is
    not seen (the trace shows one member of it)."""
    if jax.default_backend() != "cpu" or unbatched_cpu_linalg_active():
        return
    if batch * n ** 3 / 3.0 < 2e5:
        return
    warnings.warn(
        f"{batch} {what} traced for a CPU outside jaxmdrl.utils.unbatched_cpu_linalg(): "
        f"jaxlib's batched LAPACK Cholesky can wedge XLA:CPU for good at this size; make the "
        f"first call inside 'with unbatched_cpu_linalg():'{hint}", RuntimeWarning, stacklevel=3)


@contextlib.contextmanager
def unbatched_cpu_linalg(cholesky: str = "lapack-per-matrix"):
    """While active, batched ``cholesky`` and ``triangular_solve`` on the CPU do not lower to
    jaxlib's batched LAPACK custom calls, whose kernels spread a batch over XLA's intra-op
    thread pool (``ParallelBatchMap``) and can wedge it for good when the pool is small (the
    known issue in :mod:`jaxmdrl.envs.backends` and :mod:`jaxmdrl.discrepancy._sim`; brax's
    trainers on an MJX env get it from :func:`jaxmdrl.envs.brax_env.trainer_compat`).

    ``triangular_solve`` always lowers to the HLO op (expanded by XLA). The default
    ``cholesky="lapack-per-matrix"`` keeps LAPACK's ``potrf`` but calls it on one matrix at a
    time in a loop over the batch, so no call has a batch to spread; ``"hlo"`` lowers the
    factorisation to the HLO op too (what the discrepancy replay used until 2026-12-22).
    Measured on MJX's hexapod (2-core CPU, B = 64, 1-s episodes): 1.26 s per call per
    matrix, 1.54 s with the batched LAPACK calls, 5.5 s with the HLO Cholesky.

    Only programs lowered inside the block are affected (a jitted function lowers at its
    first call for given shapes), and JAX reuses its lowering of an inner jitted function
    (``jnp.linalg.cholesky`` is one) for the same shapes, whatever mode it was lowered in;
    other platforms are untouched. A no-op if this JAX version lays out its lowering tables
    differently.
    """
    check(cholesky in ("hlo", "lapack-per-matrix"),
          f"cholesky must be 'hlo' or 'lapack-per-matrix', got {cholesky!r}")
    try:
        from jax._src.interpreters import mlir  # noqa: PLC0415
        from jax._src.lax import linalg  # noqa: PLC0415

        table = mlir._platform_specific_lowerings["cpu"]
        prims = (linalg.cholesky_p, linalg.triangular_solve_p)
        entry = mlir.LoweringRuleEntry
    except (ImportError, AttributeError, KeyError):  # pragma: no cover - other JAX layout
        yield
        return
    saved = {p: table.pop(p) for p in prims if p in table}
    lapack = saved.get(linalg.cholesky_p)
    if cholesky == "lapack-per-matrix" and lapack is not None:
        def per_matrix(ctx, x, **params):
            aval, = ctx.avals_in
            if aval.ndim == 2:
                return lapack.rule(ctx, x, **params)
            n = aval.shape[-1]

            def loop(x):
                def one(a):
                    return linalg.cholesky_p.bind(a, **params)

                return jax.lax.map(one, x.reshape(-1, n, n)).reshape(x.shape)

            return mlir.lower_fun(loop, multiple_results=False)(ctx, x)

        table[linalg.cholesky_p] = entry(per_matrix, lapack.inline)
    _UNBATCHED_DEPTH[0] += 1
    try:
        yield
    finally:
        _UNBATCHED_DEPTH[0] -= 1
        table.pop(linalg.cholesky_p, None)
        table.update(saved)


def file_figure(nrows: int = 1, ncols: int = 1, **subplots_kw: Any):
    """``(figure, axes)`` for a plot that is only written to a file (``fig.savefig``).

    Made without ``pyplot``: nothing picks a backend or registers the figure, so a library
    call that writes a plot leaves the caller's matplotlib as it was. ``matplotlib.use("Agg")``
    here had switched a notebook's inline backend off, and every later cell's plots were
    silently lost. ``subplots_kw`` go to ``Figure.subplots``, except ``figsize``.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=subplots_kw.pop("figsize", None))
    return fig, fig.subplots(nrows, ncols, **subplots_kw)


def full_precision(fn):
    """Trace ``fn`` with every matrix product at full float32 precision.

    XLA's default precision lets NVIDIA GPUs from Ampere on run float32 products in
    TensorFloat-32 (10-bit mantissa). Numerical building blocks lose digits there that
    TF32 cannot spare: a GP's squared distances ``|a|^2 + |b|^2 - 2 a.b`` cancel and its
    inverse Cholesky factor carries the Gram matrix's condition number; CMA-ES's
    covariance updates accumulate the error over generations. The precision is
    fixed on each product when it is traced, so this holds inside a caller's ``jit``
    whatever ``jax.default_matmul_precision`` says. Differentiation rules (custom
    JVP/VJP), which JAX traces outside the primal's call, carry the decorator themselves.
    XLA:CPU computes float32 products in full precision anyway, so when the default
    backend is the CPU the decorator leaves the traced program as it was (set
    ``FULL_PRECISION_ON_CPU = True`` to mark the products there too, as the tests do; it is
    read at trace time, so call ``jax.clear_caches()`` after changing it).
    """
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        if not FULL_PRECISION_ON_CPU and jax.default_backend() == "cpu":
            return fn(*args, **kwargs)
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped


@contextlib.contextmanager
def xla_optimizations(enabled: bool, subprocesses: bool = False):
    """Compile the programs first traced in this block with XLA's optimisations on, or
    mostly off (``enabled=False``: ``jax_disable_most_optimizations``, LLVM at O0 and no
    expensive passes; faster compiles, slower runs). ``subprocesses=True`` also sets
    ``JAX_DISABLE_MOST_OPTIMIZATIONS`` for the processes started in the block, so that a
    run resumed in another process compiles, and rounds, the same. Both are restored on
    exit."""
    prev = jax.config.read("jax_disable_most_optimizations")
    prev_env = os.environ.get("JAX_DISABLE_MOST_OPTIMIZATIONS")
    jax.config.update("jax_disable_most_optimizations", not enabled)
    if subprocesses:
        os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = str(int(not enabled))
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", prev)
        if subprocesses:
            if prev_env is None:
                os.environ.pop("JAX_DISABLE_MOST_OPTIMIZATIONS", None)
            else:
                os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = prev_env


FULL_PRECISION_ON_CPU = False

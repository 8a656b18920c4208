"""The package's pytree dataclass (``jaxmdrl.utils.dataclass``): each class is its own tree
structure, so ``jit`` never runs one class's program on another.

Under ``flax.struct.dataclass`` (jaxlib 0.10.2's ``register_dataclass``), two classes with
the same field names had *equal* tree structures with different hashes, and a jitted
function now and then ran the squared-exponential kernel's program for a Matern kernel.
"""

import dataclasses
import importlib
import inspect
import pkgutil

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmdrl
from jaxmdrl import gp
from jaxmdrl.utils import dataclass, static_field


def _kernels():
    ls, lv = jnp.array([0.1, -0.3]), jnp.array(0.2)
    se, m52, m32 = gp.SquaredExpARD(ls, lv), gp.Matern52ARD(ls, lv), gp.Matern32ARD(ls, lv)
    return {"se": se, "m52": m52, "m32": m32, "sum": se + m52, "product": se * m52}


def test_classes_with_the_same_fields_have_different_structures():
    structures = {k: jax.tree_util.tree_structure(v) for k, v in _kernels().items()}
    names = list(structures)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert structures[a] != structures[b], (a, b)
    # the same class with other leaf values is the same structure (no recompilation)
    ls, lv = jnp.array([1.0, 2.0]), jnp.array(-1.0)
    assert jax.tree_util.tree_structure(gp.Matern52ARD(ls, lv)) == structures["m52"]


def test_every_package_dataclass_sharing_fields_with_another_has_its_own_structure():
    """Walk the package: every pair of our pytree classes with identical field names (the
    case that collided) gets distinct structures when built from the same leaves."""
    classes = {}
    for info in pkgutil.walk_packages(jaxmdrl.__path__, "jaxmdrl."):
        if info.name.endswith("__main__"):
            continue
        mod = importlib.import_module(info.name)
        for _, obj in inspect.getmembers(mod, inspect.isclass):
            if "_jaxmdrl_pytree" in obj.__dict__:
                classes[obj] = tuple(f.name for f in dataclasses.fields(obj))
    assert len(classes) > 30
    by_fields = {}
    for cls, names in classes.items():
        by_fields.setdefault(names, []).append(cls)
    groups = [g for g in by_fields.values() if len(g) > 1]
    assert groups, "expected classes sharing field names (the ARD kernels)"
    for group in groups:
        structs = []
        for cls in group:
            obj = object.__new__(cls)
            for f in dataclasses.fields(cls):
                object.__setattr__(obj, f.name, 0.0 if f.metadata.get("pytree_node", True) else None)
            structs.append(jax.tree_util.tree_structure(obj))
        for i in range(len(structs)):
            for j in range(i + 1, len(structs)):
                assert structs[i] != structs[j], (group[i], group[j])


def test_jit_runs_each_kernels_own_program():
    """One jitted function, called alternately on kernels of equal shapes, returns each
    kernel's value (NumPy float64 formulas)."""
    X = np.array([[0.0, 0.0], [0.3, -0.2], [1.0, 0.5]])
    f = jax.jit(lambda k, x: k(x, x))
    ls, s2 = np.exp(np.array([0.1, -0.3])), np.exp(0.2)
    r = np.sqrt((((X[:, None, :] - X[None, :, :]) / ls) ** 2).sum(-1))
    ref = {"se": s2 * np.exp(-0.5 * r ** 2),
           "m52": s2 * (1 + np.sqrt(5) * r + 5 / 3 * r ** 2) * np.exp(-np.sqrt(5) * r),
           "m32": s2 * (1 + np.sqrt(3) * r) * np.exp(-np.sqrt(3) * r)}
    ks = _kernels()
    for _ in range(3):
        for name in ("se", "m52", "m32"):
            np.testing.assert_allclose(f(ks[name], jnp.asarray(X)), ref[name], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(f(ks["sum"], jnp.asarray(X)), ref["se"] + ref["m52"], rtol=1e-5)
        np.testing.assert_allclose(f(ks["product"], jnp.asarray(X)), ref["se"] * ref["m52"],
                                   rtol=1e-5)


@dataclass
class _Toy:
    a: jnp.ndarray
    b: tuple
    size: int = static_field(default=3)

    def __post_init__(self):
        if isinstance(self.size, int) and self.size < 0:
            raise ValueError("size must be >= 0")


@dataclass
class _Twin:
    a: jnp.ndarray
    b: tuple
    size: int = static_field(default=3)


def test_leaves_static_fields_replace_and_serialization():
    toy = _Toy(jnp.arange(3.0), (jnp.ones(2), 5.0), size=4)
    leaves, treedef = jax.tree_util.tree_flatten(toy)
    assert len(leaves) == 3  # a, b[0], b[1]; size is static
    back = jax.tree_util.tree_unflatten(treedef, leaves)
    assert type(back) is _Toy and back.size == 4 and back.a is toy.a and back.b[0] is toy.b[0]
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(toy)[0]]
    assert paths == [".a", ".b[0]", ".b[1]"]
    # static values and classes are part of the structure
    assert treedef != jax.tree_util.tree_structure(toy.replace(size=5))
    assert treedef != jax.tree_util.tree_structure(_Twin(toy.a, toy.b, size=4))
    with pytest.raises(dataclasses.FrozenInstanceError):
        toy.size = 1
    with pytest.raises(ValueError, match="size must be"):
        toy.replace(size=-1)  # replace validates, as construction does
    doubled = jax.jit(lambda t: jax.tree_util.tree_map(lambda x: 2 * x, t))(toy)
    assert doubled.size == 4 and float(doubled.b[1]) == 10.0
    blob = flax.serialization.to_bytes(doubled)
    restored = flax.serialization.from_bytes(toy, blob)
    np.testing.assert_array_equal(restored.a, 2 * np.arange(3.0))
    assert float(restored.b[1]) == 10.0 and restored.size == 4
    with pytest.raises(ValueError, match="missing field"):
        flax.serialization.from_state_dict(toy, {"a": np.zeros(3)})


def test_fresh_classes_with_equal_fields_never_share_a_jitted_program():
    """The failure itself, as a rate: under ``flax.struct.dataclass`` (jaxlib 0.10.2) a
    function jitted on one class and then called on a second class with the same field ran
    the first class's program in 60 of 3,000 fresh pairs (2 %; 8 of 500 in another run).
    Here none of 200 may (a 2 % rate would pass by chance with probability 0.98^200 = 2 %)."""
    wrong = 0
    for _ in range(200):
        @dataclass
        class Plus:
            x: jnp.ndarray

            def f(self):
                return self.x + 1.0

        @dataclass
        class Times:
            x: jnp.ndarray

            def f(self):
                return self.x * 10.0

        g = jax.jit(lambda o: o.f())
        assert float(g(Plus(jnp.float32(2.0)))) == 3.0
        wrong += float(g(Times(jnp.float32(2.0)))) != 20.0
    assert wrong == 0

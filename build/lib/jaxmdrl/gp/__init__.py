"""jaxmdrl.gp — exact Gaussian-process regression as pure JAX functions.

Everything is a pytree and every function is pure, so all of it works under ``jit``,
``vmap`` (over replicates, restarts, outputs) and ``grad`` (w.r.t. hyper-parameters and
inputs). Shapes: C capacity, N/M points, D input dims, E outputs.

Typical use::

    from jaxmdrl import gp
    kernel = gp.SquaredExpARD.create(D, lengthscale=1.0, variance=1.0)
    params = gp.init_params(kernel, gp.DataMean(), num_outputs=E, noise=1e-2)
    data = gp.data_init(capacity=200, dim=D, num_outputs=E)
    data = gp.data_add_batch(data, X, Y)                # no recompilation as data grow
    params, info = gp.fit(key, params, data, gp.FitConfig(restarts=4))
    post = gp.condition(params, data)                   # Cholesky, O(C^3)
    post = gp.append(post, x_new, y_new)                # incremental, O(C^2)
    mean, var = gp.predict(post, X_test)                # [M, E], [M, E]

Kernels (leaves are log hyper-parameters): :class:`SquaredExpARD`, :class:`Matern52ARD`,
:class:`Matern32ARD`,
:class:`ConstantKernel`, sums and products (``k1 + k2``, ``k1 * k2``).
Saving and loading: every object is a ``flax.struct`` dataclass, so
``flax.serialization.to_bytes(post)`` and ``from_bytes(template, blob)`` (a template of the
same kernel, mean and capacity) store and restore a posterior or a BO state exactly.
Means: :class:`ZeroMean`, :class:`ConstantMean` (fitted), :class:`DataMean`,
:class:`FunctionMean` (``m(x)``), :class:`ParametricMean` (``m(x, phi)``, ``phi`` fitted
jointly with the kernels of all outputs).
"""

from jaxmdrl.gp._data import (GPData, data_add, data_add_batch, data_from_arrays, data_head,
                              data_init)
from jaxmdrl.gp._fit import FitConfig, FitInfo, fit, pilco_penalty
from jaxmdrl.gp._gp import (
    GPParams,
    GPPosterior,
    append,
    append_batch,
    condition,
    data_mean,
    default_jitter,
    init_params,
    log_marginal_likelihood,
    loo_log_predictive,
    posterior_head,
    posterior_log_marginal_likelihood,
    predict,
    predict_mean,
    predict_one,
)
from jaxmdrl.gp._kernels import (
    ConstantKernel,
    Kernel,
    Matern32ARD,
    Matern52ARD,
    Product,
    SquaredExpARD,
    Sum,
)
from jaxmdrl.gp._means import (
    ConstantMean,
    DataMean,
    FunctionMean,
    Mean,
    ParametricMean,
    ZeroMean,
)

__all__ = [
    "GPData", "data_init", "data_add", "data_add_batch", "data_from_arrays", "data_head",
    "GPParams", "GPPosterior", "init_params", "default_jitter", "data_mean",
    "condition", "append", "append_batch", "predict", "predict_mean", "predict_one",
    "log_marginal_likelihood", "loo_log_predictive", "posterior_log_marginal_likelihood",
    "posterior_head",
    "FitConfig", "FitInfo", "fit", "pilco_penalty",
    "Kernel", "SquaredExpARD", "Matern52ARD", "Matern32ARD", "ConstantKernel", "Sum", "Product",
    "Mean", "ZeroMean", "ConstantMean", "DataMean", "FunctionMean", "ParametricMean",
]

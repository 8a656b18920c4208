"""Black-DROPS: black-box data-efficient policy search with GP dynamics models.

Chatzilygeroudis, Rama, Kaushik, Goepp, Vassiliades & Mouret, "Black-Box Data-efficient
Policy Search for Robotics", IROS 2017 (resibots/blackdrops), and its GP-MI model
(Chatzilygeroudis & Mouret, ICRA 2018; see :mod:`jaxmdrl.methods.gpmi`).

The loop (``blackdrops.hpp::learn``): one episode with uniformly random actions, then per
episode (1) fit the dynamics model on all (state, action, state change) tuples, (2)
optimise the policy on the model with CMA-ES, (3) run it on the system and add the data.

- Model: one GP per state dimension E = S predicting the state change
  ``s_{t+1} - s_t`` from ``z_t = (features(s_t), u_t)`` (angles as (cos, sin)), SE-ARD
  kernels, hyper-parameters by maximum likelihood with PILCO's penalty
  (:func:`jaxmdrl.gp.fit`). Data live in a fixed-capacity :class:`jaxmdrl.gp.GPData`.
  The prior mean is zero (``prior="none"``), a simulator with fixed, possibly wrong
  parameters (``"fixed"``), the simulator with parameters fitted jointly with the
  kernels (``"gpmi"``), or no GP at all: the simulator with parameters fitted by
  one-step error (``"mi"``, pure model identification).
- Policy evaluation (paper sec. III-B, eq. 9-10): a rollout on the model draws every
  step from the GP's predictive distribution, each output clipped to mu +/- sigma
  (``system.hpp::predict_policy``); the return of one rollout is a noisy measurement of
  the expected return; a candidate's value is the mean of R of them (the current
  reference's ``opt_evals``). The policy sees the state plus the learned observation
  noise, as on the system (PILCO's ``propagated.m``). The CMA-ES population x rollouts
  is one vmapped computation.
- Optimiser: :func:`jaxmdrl.cmaes.minimize` with IPOP restarts, elitism, bounds
  [-5, 5] (the reference's ``-m -1 -r 1 -b 5 -e 1 -u -s``; UH-CMA-ES uncertainty
  handling is an option, off by default: see :class:`BlackDropsConfig`), started from
  small weights, the answer picked between the run's mean and best-seen candidate by
  fresh rollouts (:func:`optimise_policy`).

Everything is a pure function of a key and a traced :class:`BlackDropsState`; the
static :class:`BlackDropsConfig` fixes all sizes. :func:`run` is the whole experiment
(jittable; vmap it over keys for replicates). The CLI drives the same three phase
functions episode by episode to time model learning and policy optimisation apart.

Shapes: S state dim, A actions, F model features, Z = F + A GP inputs, C data capacity,
P CMA-ES population capacity, R rollouts per candidate, T horizon, D policy parameters.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from jaxmdrl import cmaes, gp
from jaxmdrl.envs._episodic import Episode, EpisodicTask
from jaxmdrl.policies import NNPolicy, make_policy
from jaxmdrl.utils import check, dataclass, field, file_figure, static_field

PRIORS = ("none", "fixed", "gpmi", "mi")


@dataclass
class PriorDelta:
    """The simulator as a GP mean: ``m(z, log_phi) = step(s, u, exp(log_phi)) - s`` with
    ``s = task.state_from_input(z[:F])``, ``u = z[F:]`` (GP-MI's ``MeanFunc``). Static
    and hashable, so the same prior never recompiles."""

    task: EpisodicTask = static_field()

    def __call__(self, z, log_phi):
        F = self.task.model_input_dim
        s = self.task.state_from_input(z[:F])
        return self.task.analytic_step(s, z[F:], jnp.exp(log_phi)) - s


@dataclass
class BlackDropsConfig:
    """Static settings of a Black-DROPS / GP-MI experiment (changing one recompiles).

    ``task``: the system; ``policy``: a policy of :mod:`jaxmdrl.policies` (default: the
    reference's NN, 10 tanh units, inputs divided by the task's limits); ``episodes``:
    learned episodes after the random one; ``capacity``: GP data rows (default all the
    episodes); ``rollouts``: model rollouts R per candidate evaluation (the mean is the
    candidate's value; the current reference's ``opt_evals`` is 5); ``stochastic``: sample
    the GP (False: mean model, the paper's "No var" ablation); ``policy_obs_noise``: the
    policy sees noisy states in model rollouts (:func:`observation_noise_sd`); ``bound``:
    box of the policy parameters; ``init_bound``: the first optimisation starts from
    parameters uniform in ``[-init_bound, init_bound]`` (see :func:`init`); ``sigma0``:
    initial CMA-ES step size; ``popsize``: CMA-ES lambda0 (0 = 4 + 3 ln D, libcmaes'
    16 for the cart-pole network); ``max_restarts``: IPOP restarts; ``uh_treatment``: what
    uncertainty handling raises (``"sigma"``: libcmaes' step-size increase);
    ``max_evals``: evaluation budget of one CMA-ES run (candidate evaluations, each of
    R rollouts); ``starts``: independent CMA-ES runs per optimisation, side by side
    (vmapped; the first from the current parameters, the others from fresh draws in
    ``+/- init_bound``); ``select_rollouts``: fresh rollouts that pick the answer among
    the runs' means and best-seen candidates (:func:`optimise_policy`); ``tolfun``:
    CMA-ES f-range stop (on returns); ``prior``: one of ``PRIORS``; ``phi0``: the (wrong)
    simulator parameters the prior starts from; ``fit``: :class:`jaxmdrl.gp.FitConfig`;
    ``mi_steps``: Adam steps of the one-step-error fit (``prior="mi"``).

    The cart-pole's settings (:data:`SYSTEM_DEFAULTS`, what :func:`system_config` and the
    command use): 4 starts of 12 000 evaluations each. One CMA-ES run lands in a slow
    swing-up mode (one pump more) about half the time whatever its budget (below), on the
    exact model as in the loop; K runs with the answer picked by fresh rollouts miss only
    if all K do. MJX, 20 s of interaction, solved by 20 s: 4 x 12 000 evaluations 8 / 8 / 7
    of 10 (2-core CPU, seeds 0 / 1 / 2; 428-520 s for 10 replicates) and 23 / 32 (H100, seed 3;
    1.5 s per episode for 32); 4 x 36 000: 8 / 10 and 9 / 10 (CPU, seeds 1, 2; ~1500 s per 10)
    and 23 / 32 and 25 / 32 (H100, seeds 0, 3; 4.1-4.3 s per episode), where one run of
    36 000 solved 3 / 10 and 4 / 10 (CPU, the same seeds) and 9-14 / 32 (H100).

    The class defaults (one run: lambda0 64, R = 2 rollouts, 36 000 evaluations, no
    uncertainty handling, start in +/- 0.5, answer picked by 32 fresh rollouts; the
    pendubot's) were the best single-run settings measured for the
    cart-pole within the 10-minute 2-core CPU budget (MJX, 20 s of interaction, seeds 0 / 1
    / 2 / 3 x 10 replicates): 8 / 3 / 4 / 5 of 10 solved by 20 s (6 / 2 / 2 / 3 by 16 s), 20
    of 40 in all, 371-443 s wall / 633-765 CPU-s per 10 replicates on an idle 2-core CPU. 12 000
    evaluations (the earlier default): 7 / 1 / 1 of 10 (9 of 30; 226 s per 10 on the
    idle CPU), and 14 of 32 on an H100 (seed 0). On an H100 (32 replicates) 36 000
    evaluations solve 9-12 of 32 (2 / 8 / 16 rollouts), and 200 000 evaluations 10 of 32:
    in the learning loop a larger budget does not help, while on the exact model
    (``prior="mi"``, 16 seeds) it does: 12 000 evaluations reach the fast swing-up
    (model return >= 28 of ~32) in 5 runs and 48 000 in 8; there lambda 16 / 128 / 256, 2-4
    parallel runs sharing that budget, sigma0 0.5 / 2 and a +/- 2 first draw do no better
    (discrete swing-up modes: one pump more or less). R = 4 x 6000 evaluations (the same
    24 000 model rollouts, half the generations): 2 of 20, median 14.1, upper quartile
    23.0. Averaging fewer rollouts costs less than CMA-ES loses by adapting half as often (exact model,
    8 seeds: median 12.2 vs 26.6, 0 vs 4 above 28); lambda0 32 at R = 4 x 6000 did better
    on the exact model (3 of 8) but not in the loop (1 of 10, median 12.0). The reference
    (``-m -1 -r 1 -b 5 -e 1 -u -s``) lets a lambda-16 UH-CMA-ES on single rollouts run to
    convergence (up to 900 (D + 3)^2 evaluations, ~10^5-10^6, hence its 8-12 cores);
    within this budget UH's step-size increase keeps the run from converging (exact model,
    3 seeds: best-seen policies at 12.0 / 11.8 / 26.8 on the system with UH, 8.8 / 30.2 /
    26.9 without), and its flat-history stop (``tolfun`` 1 instead of 1e-6) fires too late
    for IPOP restarts to matter (exact model, 8 seeds: no restart within 6000 evaluations,
    0.4 per run within 12 000, 1 vs 2 runs above 28).
    """

    task: EpisodicTask = static_field()
    policy: object = static_field(default=None)
    episodes: int = static_field(default=5)
    capacity: int = static_field(default=0)
    rollouts: int = static_field(default=2)
    stochastic: bool = static_field(default=True)
    policy_obs_noise: bool = static_field(default=True)
    bound: float = static_field(default=5.0)
    init_bound: float = static_field(default=0.5)
    sigma0: float = static_field(default=1.0)
    popsize: int = static_field(default=64)
    max_restarts: int = static_field(default=1)
    elitism: bool = static_field(default=True)
    uncertainty: bool = static_field(default=False)
    uh_treatment: str = static_field(default="sigma")
    max_evals: int = static_field(default=36000)
    select_rollouts: int = static_field(default=32)
    starts: int = static_field(default=1)
    tolfun: float = static_field(default=1e-6)
    prior: str = static_field(default="none")
    phi0: tuple | None = static_field(default=None)
    fit: gp.FitConfig = static_field(default=gp.FitConfig(
        optimizer="lbfgs", max_steps=60, restarts=1, penalty=True))
    mi_steps: int = static_field(default=300)

    def __post_init__(self):
        if self.policy is None:
            object.__setattr__(self, "policy", default_policy(self.task))
        if self.capacity == 0:
            object.__setattr__(self, "capacity", (self.episodes + 1) * self.task.horizon)
        if self.phi0 is None:
            object.__setattr__(self, "phi0", tuple(float(v) for v in self.task.PHI_TRUE))

    def validate(self) -> BlackDropsConfig:
        check(self.prior in PRIORS, f"unknown prior {self.prior!r}; choose one of {PRIORS}")
        check(self.episodes >= 0, "episodes must be >= 0")
        check(self.rollouts >= 1, "rollouts must be >= 1")
        check(self.starts >= 1, "starts must be >= 1")
        check(len(self.phi0) == len(self.task.PHI_NAMES),
              f"phi0 needs {len(self.task.PHI_NAMES)} values {self.task.PHI_NAMES}")
        check(all(v > 0 for v in self.phi0), "phi0 values must be positive")
        return self

    @property
    def num_inputs(self) -> int:
        return self.task.model_input_dim + self.task.action_dim

    @property
    def cmaes_config(self) -> cmaes.CMAESConfig:
        return cmaes.CMAESConfig(dim=self.policy.num_params, popsize=self.popsize,
                                 restarts="ipop" if self.max_restarts > 0 else "none",
                                 max_restarts=max(self.max_restarts, 1),
                                 elitism=self.elitism, uncertainty=self.uncertainty,
                                 uh_treatment=self.uh_treatment,
                                 tolfun=self.tolfun, tolfunhist=self.tolfun)


def default_policy(task: EpisodicTask, hidden: int = 10) -> NNPolicy:
    """The reference's NN policy for ``task``: 10 tanh units, inputs / limits, +/- max_u;
    activation factor ``af`` 1 (cart-pole) or 5 (pendubot, GP-MI's pendubot.cpp)."""
    af = 5.0 if task.ASSET == "pendubot" else 1.0
    return make_policy("nn", task.model_input_dim, task.action_dim, max_u=task.MAX_U,
                       input_limits=task.policy_input_limits(), hidden=hidden, af=af)


# Settings per system that differ from BlackDropsConfig's defaults (what the command, the
# bench and the notebook use). Learned episodes: the cart-pole's 4 are the 20-s acceptance
# budget, the pendubot gets 8 (GP-MI solves 6 of 10 within them, seed 0). Policy search:
# the cart-pole runs 4 independent CMA-ES runs of 12 000 evaluations (see
# BlackDropsConfig); the pendubot keeps one run of 36 000 (4 starts unmeasured there).
SYSTEM_DEFAULTS = {"cartpole": dict(episodes=4, starts=4, max_evals=12000),
                   "pendubot": dict(episodes=8)}


def system_config(task: EpisodicTask, policy=None, **kwargs) -> BlackDropsConfig:
    """A :class:`BlackDropsConfig` with the defaults used for ``task``
    (:data:`SYSTEM_DEFAULTS`, then ``kwargs``; None values are dropped, so CLI arguments
    can be passed through)."""
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    kwargs = {**SYSTEM_DEFAULTS.get(task.ASSET, {}), **kwargs}
    return BlackDropsConfig(task=task, policy=policy, **kwargs)


@dataclass
class BlackDropsState:
    """Traced learning state of one replicate.

    ``data``: GP data (inputs ``[C, Z]``, state changes ``[C, S]``); ``gp_params``: the
    current hyper-parameters (warm start of the next fit); ``log_phi [len(phi)]``: the
    simulator parameters of the prior (log); ``policy_params [D]``; ``episode []``
    episodes run so far (the random one included).
    """

    data: gp.GPData
    gp_params: gp.GPParams
    log_phi: jax.Array
    policy_params: jax.Array
    episode: jax.Array


@dataclass
class EpisodeRecord:
    """What one episode leaves behind (all traced, stacked over episodes by :func:`run`).

    ``reward []`` return on the system (true states), ``rewards [T]`` per step,
    ``solved []`` the task's acceptance test, ``interaction_s []`` seconds of system
    time so far, ``model_reward []`` the optimiser's best model return (mean over R
    rollouts; NaN for the random episode), ``evals []`` model evaluations, ``phi [.]`` the
    prior's simulator parameters after the fit, ``lml []`` summed log marginal
    likelihood of the fitted model.
    """

    reward: jax.Array
    rewards: jax.Array
    solved: jax.Array
    interaction_s: jax.Array
    model_reward: jax.Array
    evals: jax.Array
    phi: jax.Array
    lml: jax.Array
    states: jax.Array = field(default=None)


# --------------------------------------------------------------------------- models


def _initial_gp_params(config: BlackDropsConfig) -> gp.GPParams:
    S = config.task.state_dim
    kernel = gp.SquaredExpARD.create(config.num_inputs, lengthscale=1.0, variance=0.1)
    if config.prior in ("fixed", "gpmi"):
        mean = gp.ParametricMean(jnp.log(jnp.asarray(config.phi0)), PriorDelta(config.task))
    else:
        mean = gp.ZeroMean()
    return gp.init_params(kernel, mean, num_outputs=S, noise=1e-4)


def _fit_config(config: BlackDropsConfig) -> gp.FitConfig:
    fit = config.fit
    if config.prior == "fixed":
        fit = fit.replace(fit_mean=False)
    return fit


def episode_data(task: EpisodicTask, ep: Episode):
    """GP inputs ``[T, Z]`` and targets ``[T, S]`` (observed state changes) of an episode."""
    Z = jnp.concatenate([task.model_input(ep.obs[:-1]), ep.actions], axis=-1)
    return Z, ep.obs[1:] - ep.obs[:-1]


def _head(data: gp.GPData, rows: int | None) -> gp.GPData:
    return data if rows is None else gp.data_head(data, rows)


def fit_model(key, config: BlackDropsConfig, state: BlackDropsState, rows: int | None = None):
    """Model learning: fit the prior/GP on ``state.data``.

    Returns ``(state, model, lml)`` where ``model`` is a :class:`jaxmdrl.gp.GPPosterior`
    (or, for ``prior="mi"``, the fitted ``log_phi``) and ``lml`` the summed log marginal
    likelihood (the negative one-step squared error for ``"mi"``). ``rows`` (static, >= the
    data count): fit the hyper-parameters on the first ``rows`` data rows only, the same
    likelihood (padding is masked) at O(rows^3) instead of O(C^3) per step; the returned
    posterior is conditioned on the whole capacity.
    """
    if config.prior == "mi":
        log_phi, err = fit_model_identification(_head(state.data, rows), config,
                                                state.log_phi)
        return state.replace(log_phi=log_phi), log_phi, -err
    params, info = gp.fit(key, state.gp_params, _head(state.data, rows),
                          _fit_config(config))
    post = gp.condition(params, state.data)
    log_phi = params.mean.phi if config.prior in ("fixed", "gpmi") else state.log_phi
    return state.replace(gp_params=params, log_phi=log_phi), post, jnp.sum(info.lml)


def fit_model_identification(data: gp.GPData, config: BlackDropsConfig, log_phi0):
    """Pure model identification (GP-MI's ``-DONLYMI`` baseline, ``mi_model.hpp``):
    ``log_phi`` minimising the mean squared one-step error of the simulator on the data,
    by Adam on gradients through the simulator (the reference uses Subplex).
    Returns ``(log_phi, mse)``."""
    prior = PriorDelta(config.task)
    mask = data.mask.astype(data.X.dtype)
    n = jnp.maximum(data.count, 1).astype(data.X.dtype)

    def loss(lp):
        pred = jax.vmap(prior, in_axes=(0, None))(data.X, lp)
        err = jnp.sum((pred - data.Y) ** 2, axis=-1)
        return jnp.sum(jnp.where(mask > 0, err, 0.0)) / n

    opt = optax.adam(0.02)

    def step(carry, _):
        lp, s = carry
        g = jax.grad(loss)(lp)
        u, s = opt.update(g, s, lp)
        return (optax.apply_updates(lp, u), s), None

    (lp, _), _ = jax.lax.scan(step, (log_phi0, opt.init(log_phi0)), None, length=config.mi_steps)
    return lp, loss(lp)


def truncate_model(config: BlackDropsConfig, model, rows: int):
    """The same model on the first ``rows`` data rows only (:func:`jaxmdrl.gp.posterior_head`;
    static, ``rows`` >= the data count): predictions unchanged, a rollout step O(rows^2)
    instead of O(C^2) per query. ``prior="mi"`` models have no data and are returned as
    they are."""
    if config.prior == "mi":
        return model
    return gp.posterior_head(model, rows)


def model_predict(config: BlackDropsConfig, model, Zq):
    """Predictive mean and variance ``[M, S]`` of the state change at ``Zq [M, Z]``."""
    if config.prior == "mi":
        mean = jax.vmap(PriorDelta(config.task), in_axes=(0, None))(Zq, model)
        return mean, jnp.zeros_like(mean)
    return gp.predict(model, Zq)


# --------------------------------------------------------------------------- rollouts


def sample_delta(key, mean, var):
    """One draw per entry of N(mean, var) clipped to mean +/- sigma (Black-DROPS'
    ``predict_policy``); ``mean``, ``var`` ``[M, S]``."""
    eps = jnp.clip(jax.random.normal(key, mean.shape, mean.dtype), -1.0, 1.0)
    return mean + jnp.sqrt(var) * eps


def observation_noise_sd(config: BlackDropsConfig, model) -> jax.Array:
    """Standard deviation ``[S]`` of the observation noise the policy sees in model
    rollouts. On the system the policy acts on ``s + N(0, sigma_obs^2)``; the GP's learned
    noise variance of a state *change* is that of two observations, so (PILCO's
    ``propagated.m``, which adds half the learned noise variance to the state before the
    policy) ``sigma_obs^2 = sigma_n^2 / 2``. Zero for ``prior="mi"`` (no noise model), for
    the deterministic mean model (``stochastic`` off) and when ``config.policy_obs_noise``
    is off (the reference Black-DROPS code's rollouts)."""
    S = config.task.state_dim
    if not (config.policy_obs_noise and config.stochastic) or config.prior == "mi":
        return jnp.zeros((S,))
    return jnp.sqrt(0.5 * jnp.exp(model.params.log_noise))


def model_returns(key, config: BlackDropsConfig, model, params):
    """Returns of ``params [P, D]`` on the model, ``[P, R]`` (R = ``config.rollouts``).

    Every rollout starts from the task's initial distribution; every step draws
    ``s_{t+1} = s_t + mu + sigma * clip(eps, -1, 1)``, ``eps ~ N(0, I)`` (per output), or the
    mean when ``config.stochastic`` is off; the return is the sum of the task's reward of
    the T states reached. The policy sees ``s_t + N(0, sigma_obs^2)``
    (:func:`observation_noise_sd`), as it sees noisy observations on the system. The
    P x R rollouts advance together: one GP query of P R points per step.
    """
    task, policy = config.task, config.policy
    P, R, S, T = params.shape[0], config.rollouts, task.state_dim, task.horizon
    key_init, key_steps = jax.random.split(key)
    s0 = jax.vmap(task.reset)(jax.random.split(key_init, P * R)).reshape(P, R, S)
    obs_sd = observation_noise_sd(config, model).astype(s0.dtype)

    def body(carry, _):
        s, k = carry
        k, key_step, key_obs = jax.random.split(k, 3)
        feats = task.model_input(s)  # [P, R, F]
        # the policy acts on a noisy observation, as on the system (the GP itself is queried
        # at the model state): a policy tuned on clean states is never tested against the
        # perturbation the system's observation noise gives it
        obs = s + obs_sd * jax.random.normal(key_obs, s.shape, s.dtype)
        u = jax.vmap(policy.apply)(params, task.model_input(obs))  # [P, R, A]
        Zq = jnp.concatenate([feats, u], axis=-1).reshape(P * R, -1)
        mean, var = model_predict(config, model, Zq)
        delta = sample_delta(key_step, mean, var) if config.stochastic else mean
        s1 = s + delta.reshape(P, R, S)
        s1 = jnp.where(jnp.isfinite(s1), s1, s)  # a diverging model step is masked
        return (s1, k), task.reward(s1)

    _, rewards = jax.lax.scan(body, (s0, key_steps), None, length=T)  # [T, P, R]
    return jnp.sum(rewards, axis=0)


def optimise_policy(key, config: BlackDropsConfig, state: BlackDropsState, model):
    """Policy optimisation on the model: maximise the mean return of R stochastic
    rollouts with IPOP-CMA-ES (bounds, elitism, optional uncertainty handling), from the
    current parameters; with ``config.starts`` K > 1, K independent runs side by side
    (vmapped), the others from fresh draws in ``+/- init_bound``. Returns
    ``(state, result)`` with the :class:`jaxmdrl.cmaes.CMAESResult` of the run that gave
    the answer (its ``evals`` the count of all K runs).

    The answer is chosen between the two recommendations of a noisy CMA-ES run, the
    distribution mean (limbo's answer with uncertainty handling) and the best-seen
    candidate (its answer otherwise), by the mean return of ``config.select_rollouts``
    fresh model rollouts each (0: the reference's fixed rule). Neither rule is safe
    within a bounded budget: the mean of an unconverged run is an average of diverse
    policies (exact cart-pole model, 6000 evaluations of 4 rollouts, UH by sigma: mean
    6.5 / 4.9 / 9.7 against best-seen 12.0 / 11.8 / 26.8 on the system, 3 seeds), and the
    best-seen value is biased upwards by the noise that selected it.
    """
    b = config.bound
    K = config.starts
    key_opt, key_sel = jax.random.split(key)

    def objective(k, X):
        return jnp.mean(model_returns(k, config, model, X), axis=-1)

    def one_run(k, x0):
        return cmaes.minimize(objective, x0, config.sigma0, k,
                              config=config.cmaes_config, maximize=True, noisy=True,
                              lower=-b, upper=b, max_evals=config.max_evals,
                              ftarget=float("inf"))  # no target (-inf is for minimising)

    # start 0 continues from the current parameters (the reference's warm start); the
    # others from fresh small draws, so that they can land in other swing-up modes
    if K == 1:  # (the same keys and program as before starts existed)
        runs = jax.tree_util.tree_map(lambda a: a[None],
                                      one_run(key_opt, state.policy_params))
    else:
        key_opt, key_x0 = jax.random.split(key_opt)
        fresh = jax.vmap(lambda k: config.policy.random_params(k, config.init_bound))(
            jax.random.split(key_x0, K))
        x0s = fresh.at[0].set(state.policy_params)  # [K, D]
        runs = jax.vmap(one_run)(jax.random.split(key_opt, K), x0s)  # leaves [K, ...]
    mean_x = cmaes.to_bounds(runs.state.mean, -b, b)  # [K, D]
    mean_x = jnp.where(jnp.all(jnp.isfinite(mean_x), -1, keepdims=True), mean_x, runs.best_x)
    if config.select_rollouts > 0:
        cands = jnp.concatenate([mean_x, runs.best_x])  # [2K, D]
        sel = config.replace(rollouts=config.select_rollouts)
        vals = jnp.mean(model_returns(key_sel, sel, model, cands), axis=-1)
        vals = jnp.where(jnp.isfinite(vals), vals, -jnp.inf)
        pick = jnp.argmax(vals)
        best, run = cands[pick], pick % K
    else:
        run = jnp.argmax(runs.best_f)
        best = mean_x[run] if config.uncertainty else runs.best_x[run]
    res = jax.tree_util.tree_map(lambda a: a[run], runs)
    res = res.replace(evals=jnp.sum(runs.evals))  # the budget of all the starts
    return state.replace(policy_params=best), res


def run_on_system(key, config: BlackDropsConfig, state: BlackDropsState, random: bool = False):
    """Run the current policy (or uniform random actions) for one episode on the system
    and add its transitions to the data. Returns ``(state, episode)``."""
    task, policy = config.task, config.policy
    if random:
        ep = task.run_episode(key, task.random_action)
    else:
        ep = task.run_episode(key, lambda k, p, o: policy.apply(p, task.model_input(o)),
                              state.policy_params)
    Z, dY = episode_data(task, ep)
    valid = jnp.all(jnp.isfinite(Z), -1) & jnp.all(jnp.isfinite(dY), -1)
    data = gp.data_add_batch(state.data, Z, dY, valid)
    return state.replace(data=data, episode=state.episode + 1), ep


# --------------------------------------------------------------------------- the loop


def init(key, config: BlackDropsConfig):
    """Initial state and the random first episode. Returns ``(state, EpisodeRecord)``.

    The first policy optimisation starts from small parameters (uniform in
    ``+/- config.init_bound``, 0.5): an unsaturated, nearly linear network. The reference
    draws them in the whole box ``[-5, 5]``, where the 10 tanh units of the cart-pole
    network are saturated (pre-activations of ~10): a bang-bang policy, discontinuous in
    the state. Measured on the exact cart-pole model (CMA-ES lambda 64, 4 rollouts per
    evaluation, 25 000 evaluations, 3 seeds), from the box 1 of 3 runs found a policy
    that swings up and balances robustly on the system (mean return 31.7, others 15.2
    and 8.5), from +/- 0.5 all 3 did (29.9, 32.0, 28.6; solved in 80-100 % of system
    episodes)."""
    key_params, key_ep = jax.random.split(key)
    task = config.task
    dtype = jnp.result_type(float)
    state = BlackDropsState(
        data=gp.data_init(config.capacity, config.num_inputs, task.state_dim, dtype),
        gp_params=_initial_gp_params(config),
        log_phi=jnp.log(jnp.asarray(config.phi0, dtype)),
        policy_params=config.policy.random_params(key_params, config.init_bound),
        episode=jnp.zeros((), jnp.int32))
    state, ep = run_on_system(key_ep, config, state, random=True)
    nan = jnp.asarray(jnp.nan, dtype)
    return state, _record(config, state, ep, nan, jnp.zeros((), jnp.int32), nan)


def _record(config, state, ep, model_reward, evals, lml) -> EpisodeRecord:
    task = config.task
    return EpisodeRecord(reward=jnp.sum(ep.rewards), rewards=ep.rewards,
                         solved=task.solved(ep.rewards),
                         interaction_s=state.episode.astype(ep.rewards.dtype) * task.horizon_s,
                         model_reward=model_reward, evals=evals, phi=jnp.exp(state.log_phi),
                         lml=lml, states=ep.states)


def learning_step(key, config: BlackDropsConfig, state: BlackDropsState):
    """One learned episode: model -> optimise -> run. Returns ``(state, EpisodeRecord)``."""
    key_fit, key_opt, key_run = jax.random.split(key, 3)
    state, model, lml = fit_model(key_fit, config, state)
    state, res = optimise_policy(key_opt, config, state, model)
    state, ep = run_on_system(key_run, config, state)
    return state, _record(config, state, ep, res.best_f, res.evals, lml)


def run(key, config: BlackDropsConfig):
    """The whole experiment (random episode + ``config.episodes`` learned ones) as one
    pure function: jit it, vmap it over keys for replicates.

    Returns ``(state, records)``; ``records`` is an :class:`EpisodeRecord` whose leaves
    have a leading axis of ``episodes + 1`` (the random episode first).
    """
    key_init, key_loop = jax.random.split(key)
    state, rec0 = init(key_init, config)
    def body(carry, _):
        s, k = carry
        k, key_step = jax.random.split(k)
        s, rec = learning_step(key_step, config, s)
        return (s, k), rec

    (state, _), recs = jax.lax.scan(body, (state, key_loop), None, length=config.episodes)
    records = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), rec0, recs)
    return state, records


def episodes_to_solve(solved) -> jax.Array:
    """Index (1-based count of episodes, random one included) of the first solved episode
    along the last axis of ``solved [..., E]``; ``E + 1`` when never solved."""
    E = solved.shape[-1]
    idx = jnp.argmax(solved, axis=-1) + 1
    return jnp.where(jnp.any(solved, axis=-1), idx, E + 1)


# --------------------------------------------------------------------------- driver


def make_system(name: str, backend: str = "mjx") -> EpisodicTask:
    """The task of ``--system name`` (``cartpole`` or ``pendubot``)."""
    from jaxmdrl.envs.cartpole import CartPole
    from jaxmdrl.envs.pendubot import Pendubot

    systems = {"cartpole": CartPole, "pendubot": Pendubot}
    check(name in systems, f"unknown system {name!r}; choose one of {sorted(systems)}")
    check(backend in ("mjx", "analytic"), f"unknown backend {backend!r}; use mjx or analytic")
    return systems[name](backend=backend)


class ReplicatedRun:
    """Episode-by-episode driver of R replicates (one vmapped, compiled call per phase).

    ``phases`` are compiled ahead of time (:attr:`compile_s`), so the wall times of model
    learning, policy optimisation and the system episode are measured apart, per episode,
    for the whole batch of replicates. :meth:`episodes` yields one dict per episode.

    Unlike :func:`run` (one scan at the full data capacity C), the optimisation of learned
    episode e fits and rolls out the model on the ``e T`` rows the data can hold by then
    (``fit_model(rows=...)``, :func:`truncate_model`), compiled once per episode: the same
    model, at O((e T)^3) instead of O(C^3) per fit step and O((e T)^2) instead of O(C^2)
    per GP query.
    """

    def __init__(self, config: BlackDropsConfig, key, replicates: int):
        import time

        self.config = config
        self.R = replicates
        keys = jax.random.split(key, replicates + 1)
        self._key = keys[0]
        keys_rep = keys[1:]
        t0 = time.perf_counter()
        init_v = jax.jit(jax.vmap(lambda k: init(k, config)))
        self.state, rec = init_v(keys_rep)
        jax.block_until_ready(self.state)
        self.init_s = time.perf_counter() - t0
        self.first = rec
        self.episodes_done = 0  # learned episodes run (or restored from a checkpoint)
        fit_v = jax.jit(jax.vmap(lambda k, s: fit_model(k, config, s)))
        run_v = jax.jit(jax.vmap(lambda k, s: run_on_system(k, config, s)))
        k = jax.random.split(jax.random.key(0), replicates)
        t0 = time.perf_counter()
        _, self._model_shape, _ = jax.eval_shape(fit_v, k, self.state)
        self._run = run_v.lower(k, self.state).compile()
        self._phases = {}
        self.compile_s = time.perf_counter() - t0
        self._compile_phases(1)

    def _rows(self, episode: int) -> int:
        """Data rows the optimisation of learned episode ``episode`` (1-based) can use:
        the random episode and the ``episode - 1`` learned ones before it."""
        return min(episode * self.config.task.horizon, self.config.capacity)

    def _compile_phases(self, episode: int):
        """Model learning and policy optimisation for the data size of ``episode``,
        compiled once per size (``fit_model(rows=...)``, :func:`truncate_model`); the
        compile time is added to :attr:`compile_s`. Returns ``(fit, opt)``."""
        import time

        rows = self._rows(episode)
        if rows not in self._phases:
            config = self.config
            fit_v = jax.jit(jax.vmap(lambda k, s: fit_model(k, config, s, rows)))
            opt_v = jax.jit(jax.vmap(lambda k, s, m: optimise_policy(
                k, config, s, truncate_model(config, m, rows))))
            k = jax.random.split(jax.random.key(0), self.R)
            t0 = time.perf_counter()
            self._phases[rows] = (fit_v.lower(k, self.state).compile(),
                                  opt_v.lower(k, self.state, self._model_shape).compile())
            self.compile_s += time.perf_counter() - t0
        return self._phases[rows]

    def snapshot(self) -> dict:
        """What the next episodes depend on, as NumPy arrays for a checkpoint: the carried
        key, every leaf of the replicates' state and the learned episodes done."""
        import numpy as np

        out = {f"state{i}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(self.state))}
        out["key"] = np.asarray(jax.random.key_data(self._key))
        out["episodes_done"] = np.asarray(self.episodes_done)
        return out

    def restore(self, arrays: dict) -> None:
        """Continue from a :meth:`snapshot` of a driver built with the same config, key and
        replicates: :meth:`episodes` then yields the episodes after the saved ones, the
        same arrays as a run that was never stopped."""
        leaves, treedef = jax.tree.flatten(self.state)
        for i, a in enumerate(leaves):
            got = arrays.get(f"state{i}")
            check(got is not None and got.shape == a.shape,
                  "the checkpoint's Black-DROPS state does not fit this run's settings "
                  f"(leaf {i}); rerun with the settings it was written with")
        self.state = jax.tree.unflatten(treedef, [jnp.asarray(arrays[f"state{i}"], a.dtype)
                                                  for i, a in enumerate(leaves)])
        self._key = jax.random.wrap_key_data(jnp.asarray(arrays["key"]),
                                             impl=jax.random.key_impl(self._key))
        self.episodes_done = int(arrays["episodes_done"])

    def episodes(self):
        import time

        for episode in range(self.episodes_done + 1, self.config.episodes + 1):
            fit, opt = self._compile_phases(episode)
            self._key, kf, ko, kr = jax.random.split(self._key, 4)
            kf, ko, kr = (jax.random.split(k, self.R) for k in (kf, ko, kr))
            t0 = time.perf_counter()
            state, model, lml = fit(kf, self.state)
            jax.block_until_ready((state, model))
            t1 = time.perf_counter()
            state, res = opt(ko, state, model)
            jax.block_until_ready(state)
            t2 = time.perf_counter()
            state, ep = self._run(kr, state)
            jax.block_until_ready(ep)
            t3 = time.perf_counter()
            self.state = state
            self.episodes_done = episode
            rec = jax.vmap(lambda s, e, mr, ev, l: _record(self.config, s, e, mr, ev, l))(
                state, ep, res.best_f, res.evals, lml)
            yield {"record": rec, "fit_s": t1 - t0, "opt_s": t2 - t1, "run_s": t3 - t2}


def summarise(config: BlackDropsConfig, records: EpisodeRecord, timings=None) -> dict:
    """The ``blackdrops`` JSON of CONTRACTS.md from stacked records (leaves ``[R, E+1, ...]``).

    ``timings``: optional list (one per learned episode) of dicts with ``fit_s``, ``opt_s``,
    ``run_s`` (wall seconds of the whole replicated batch).
    """
    import numpy as np

    task = config.task
    reward = np.asarray(records.reward)  # [R, E+1]
    solved = np.asarray(records.solved)
    inter = np.asarray(records.interaction_s)
    R, E1 = reward.shape
    n_solve = np.asarray(episodes_to_solve(jnp.asarray(solved)))  # [R], E1 + 1 = never
    ok = n_solve <= E1
    t_solve = np.where(ok, n_solve * task.horizon_s, np.inf)
    med = float(np.median(t_solve))
    phi = np.asarray(records.phi)[:, -1]  # [R, len(phi)]
    phi_true = np.asarray(task.PHI_TRUE)
    summary = {
        "system": task.ASSET,
        "prior": config.prior,
        "replicates": R,
        "solved_fraction": float(np.mean(ok)),
        "interaction_s_to_solve_median": med if np.isfinite(med) else None,
        "episodes_to_solve_median": float(np.median(np.where(ok, n_solve, np.inf)))
        if np.mean(ok) >= 0.5 else None,
        "episodes": E1,
        "interaction_s_per_episode": task.horizon_s,
        "reward_per_episode_median": np.median(reward, 0).tolist(),
        "reward_per_episode_q25": np.quantile(reward, 0.25, 0).tolist(),
        "reward_per_episode_q75": np.quantile(reward, 0.75, 0).tolist(),
        "interaction_s": np.median(inter, 0).tolist(),
        "best_possible_reward_per_step": 1.0,
    }
    if config.prior in ("fixed", "gpmi", "mi"):
        summary["phi_names"] = list(task.PHI_NAMES)
        summary["phi0"] = list(config.phi0)
        summary["phi_true"] = phi_true.tolist()
        summary["phi_final_median"] = np.median(phi, 0).tolist()
        rel = np.abs(phi / phi_true - 1.0)
        summary["phi_rel_error_max_median"] = float(np.median(rel.max(-1)))
    if timings:
        fit_s = [t["fit_s"] for t in timings]
        opt_s = [t["opt_s"] for t in timings]
        run_s = [t["run_s"] for t in timings]
        wall = [a + b + c for a, b, c in zip(fit_s, opt_s, run_s)]
        summary["wall_s_per_episode_median"] = float(np.median(wall))
        summary["model_fit_s_per_episode"] = fit_s
        summary["policy_opt_s_per_episode"] = opt_s
        summary["system_run_s_per_episode"] = run_s
        summary["wall_s_note"] = f"wall seconds of one episode for all {R} replicates (vmapped)"
    reps = []
    for r in range(R):
        reps.append({
            "reward_per_episode": reward[r].tolist(),
            "solved_per_episode": solved[r].astype(bool).tolist(),
            "episodes_to_solve": int(n_solve[r]) if ok[r] else None,
            "interaction_s_to_solve": float(t_solve[r]) if ok[r] else None,
            "model_reward_per_episode": np.asarray(records.model_reward)[r].tolist(),
            "evals_per_episode": np.asarray(records.evals)[r].tolist(),
            "phi_final": phi[r].tolist(),
        })
    return {"summary": summary, "replicates": reps}


def plot_rewards(summaries: dict, path: str, title: str = "") -> None:
    """Reward against interaction time, median and quartiles over replicates (one curve
    per entry of ``summaries``: label -> summary dict), as in the reference's figures."""
    fig, ax = file_figure(figsize=(6, 4))
    for label, s in summaries.items():
        t = s["interaction_s"]
        ax.plot(t, s["reward_per_episode_median"], marker="o", label=label)
        ax.fill_between(t, s["reward_per_episode_q25"], s["reward_per_episode_q75"], alpha=0.25)
    ax.set_xlabel("interaction time (s)")
    ax.set_ylabel("episode reward on the system")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)

"""CMA-ES core: static config, traced state, ``init`` / ``ask`` / ``tell``.

Equations follow N. Hansen, "The CMA Evolution Strategy: A Tutorial" (arXiv:1604.00772,
2016/2023), Table 1 (default parameters incl. negative "active" weights) and
eqs. (38)-(48) of section 4 / Appendix A. Equation numbers below refer to that tutorial.

Glossary of shapes: D parameter dims, P = ``config.max_popsize`` (static population
capacity; only the first ``state.popsize`` rows are active, the others are masked),
H = ``config.history`` (ring buffer of per-generation f statistics), R =
``config.max_reeval`` (static capacity of re-evaluated rows for uncertainty handling).

Bounds are handled by a transformation (genotype -> phenotype), as pycma's
``BoundTransform``: CMA-ES works on an unbounded genotype, the objective is evaluated at
``to_bounds(genotype)`` which lies in ``[lower, upper]``. The map is the identity in the
interior, quadratic in a margin ``a = min((u - l) / 2, 0.05 max(|bound|, 1))`` next to
each bound and periodic (reflecting) outside (pycma's default
``BoxConstraintsLinQuadTransformation``, which the tests compare against), so it is continuous, has a continuous first
derivative, and the box is reached from every genotype. ``-inf`` / ``inf`` bounds leave a
coordinate free.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxmdrl.utils import check, dataclass, full_precision, static_field

# --- stop reasons (bitmask in ``CMAESState.stop``) -------------------------------------
STOP_TOLFUN = 1          # f range of this and the last 10 + 30 D / lam generations < tolfun
STOP_TOLFUNHIST = 2      # best-f history range < tolfunhist
STOP_TOLX = 4            # sigma * sqrt(C_ii) and sigma * p_c below tolx in every coordinate
STOP_CONDITIONCOV = 8    # condition number of C above tolcondition
STOP_NOEFFECTAXIS = 16   # adding 0.1 sigma along a principal axis does not change the mean
STOP_NOEFFECTCOORD = 32  # adding 0.2 sigma sqrt(C_ii) to a coordinate does not change the mean
STOP_STAGNATION = 64     # medians of best and median f no better than a window ago
STOP_MAXITER = 128       # generations in this restart > 100 + 150 (D + 3)^2 / sqrt(lam)
STOP_TOLUPSIGMA = 256    # sigma * max sqrt(eig C) > tolupsigma * sigma0 (divergence)
STOP_NONFINITE = 512     # C or the mean became non-finite
STOP_NAMES = {
    STOP_TOLFUN: "tolfun", STOP_TOLFUNHIST: "tolfunhist", STOP_TOLX: "tolx",
    STOP_CONDITIONCOV: "conditioncov", STOP_NOEFFECTAXIS: "noeffectaxis",
    STOP_NOEFFECTCOORD: "noeffectcoord", STOP_STAGNATION: "stagnation",
    STOP_MAXITER: "maxiter", STOP_TOLUPSIGMA: "tolupsigma", STOP_NONFINITE: "nonfinite",
}


def stop_names(stop: int) -> list[str]:
    """The names of the stop criteria set in a ``CMAESState.stop`` bitmask (host side)."""
    stop = int(stop)
    return [name for bit, name in STOP_NAMES.items() if stop & bit]


def default_popsize(dim: int) -> int:
    """Hansen's default population size lam = 4 + floor(3 ln D) (tutorial Table 1)."""
    return 4 + int(math.floor(3.0 * math.log(dim)))


@dataclass
class CMAESConfig:
    """Static configuration (changing any field recompiles).

    Attributes:
      dim: D, number of parameters.
      popsize: initial population size lam0 (0: ``4 + floor(3 ln D)``).
      max_popsize: P, static capacity of the population; IPOP/BIPOP double lam up to it
        (0: ``popsize * 2 ** max_restarts`` when restarts are on, else ``popsize``).
      restarts: ``"none"``, ``"ipop"`` (Auger & Hansen 2005: restart with lam doubled) or
        ``"bipop"`` (Hansen 2009: interleave doubled large runs with small runs of random
        lam and sigma, the regime with the smaller evaluation budget so far goes next).
      max_restarts: most restarts in one ``minimize`` run.
      active: negative recombination weights (active CMA, tutorial eq. 53) on/off.
      elitism: re-inject the best-ever genotype into every population (libcmaes
        "elitism 1"), with its Mahalanobis length clipped as for injected solutions
        (Hansen 2011, "Injecting external solutions into CMA-ES").
      uncertainty: UH-CMA-ES (Hansen, Niederberger, Guzzella, Koumoutsakos, IEEE TEC
        2009): re-evaluate ~max(0.1 lam, 2) members each generation, compute the rank
        change measure s (their eq. 2), smooth it with ``uh_cs`` and apply
        ``uh_treatment`` while noise dominates (s > 0). ``minimize`` averages
        ``state.uh_num_evals`` evaluations per candidate; with ask/tell, do the same.
      uh_theta, uh_cs, uh_alpha: UH constants (paper: 0.2, 0.3, 1 + 2 / (D + 10); 0 for
        uh_alpha means that default).
      uh_rate: fraction of lam re-evaluated (paper r_lam = max(0.1, 2 / lam)).
      uh_treatment: what UH increases while s > 0: ``"evals"`` (default; the number of
        evaluations averaged per candidate, t_eval *= uh_alpha up to ``uh_max_evals``,
        and t_eval /= uh_alpha ** 0.25 while s <= 0, down to 1; only with a noisy f),
        ``"sigma"`` (sigma *= uh_alpha, the paper's alternative and libcmaes' choice) or
        ``"both"`` (pycma's NoiseHandler). Measured on a sphere with additive noise, the
        sigma treatment alone does not lower the reachable f (C shrinks as sigma grows,
        the product stays noise-limited); averaging does.
      uh_max_evals: most evaluations averaged per candidate (``state.uh_num_evals``).
      tolfun, tolfunhist, tolx, tolcondition, tolupsigma: restart tolerances (pycma
        defaults). ``tolcondition`` is capped at 10 / eps of the dtype (8e7 in float32),
        the condition number an eigendecomposition still resolves.
      stagnation: enable the stagnation criterion.
      history: H, capacity of the per-generation f history (stagnation window).
      eigen_every: 0 = lazy eigendecomposition once more than 0.5 / (D (c1 + cmu))
        generations have passed (pycma's lazy gap; the tutorial's B.2 suggests
        1 / (10 D (c1 + cmu))); k > 0 = every k generations (1 = exactly the tutorial). The eigh of C is
        the dominant cost of a generation for D >= 20 on a CPU.
      bounded: apply ``to_bounds`` to the population (``minimize`` turns it off when
        neither lower nor upper is given; with ``False`` the state's bounds are ignored).
      noeffect: multiplier of the no-effect-axis / no-effect-coordinate steps (pycma:
        0.1 sigma d_i b_i and 0.2 sigma sqrt(C_ii)); None = 1 in float64 and 10 in
        float32, whose mean still moves usefully at steps of a few ulps.
    """

    dim: int = static_field()
    popsize: int = static_field(default=0)
    max_popsize: int = static_field(default=0)
    restarts: str = static_field(default="none")
    max_restarts: int = static_field(default=9)
    active: bool = static_field(default=True)
    elitism: bool = static_field(default=False)
    uncertainty: bool = static_field(default=False)
    uh_theta: float = static_field(default=0.2)
    uh_cs: float = static_field(default=0.3)
    uh_alpha: float = static_field(default=0.0)
    uh_rate: float = static_field(default=0.1)
    uh_treatment: str = static_field(default="evals")
    uh_max_evals: int = static_field(default=16)
    tolfun: float = static_field(default=1e-11)
    tolfunhist: float = static_field(default=1e-12)
    tolx: float = static_field(default=1e-11)
    tolcondition: float = static_field(default=1e14)
    tolupsigma: float = static_field(default=1e20)
    stagnation: bool = static_field(default=True)
    history: int = static_field(default=0)
    eigen_every: int = static_field(default=0)
    noeffect: float | None = static_field(default=None)
    bounded: bool = static_field(default=True)

    # ---- derived static sizes --------------------------------------------------------
    @property
    def lam0(self) -> int:
        return self.popsize if self.popsize > 0 else default_popsize(self.dim)

    @property
    def pmax(self) -> int:
        if self.max_popsize > 0:
            return max(self.max_popsize, self.lam0)
        if self.restarts == "none":
            return self.lam0
        return self.lam0 * 2 ** self.max_restarts

    @property
    def hcap(self) -> int:
        if self.history > 0:
            return self.history
        n = self.dim
        return int(min(20000, 140 + 100 * n ** 1.5 / self.lam0 + 30 * n / self.lam0))

    @property
    def rcap(self) -> int:
        """R, static number of rows re-evaluated when ``uncertainty`` is on."""
        return self.rcap_for(self.pmax)

    def rcap_for(self, P: int) -> int:
        """R for a population capacity P."""
        if not self.uncertainty:
            return 0
        return int(min(P, max(math.ceil(self.uh_rate * P) + 1, 3)))

    def validate(self) -> CMAESConfig:
        check(self.dim >= 1, f"CMA-ES needs dim >= 1, got {self.dim}")
        check(self.lam0 >= 2, f"CMA-ES needs popsize >= 2, got {self.lam0}")
        check(self.restarts in ("none", "ipop", "bipop"),
              f"restarts must be 'none', 'ipop' or 'bipop', got {self.restarts!r}")
        check(self.max_restarts >= 0, "max_restarts must be >= 0")
        check(self.uh_treatment in ("sigma", "evals", "both"),
              f"uh_treatment must be 'sigma', 'evals' or 'both', got {self.uh_treatment!r}")
        check(self.uh_max_evals >= 1, "uh_max_evals must be >= 1")
        return self


@dataclass
class CMAESState:
    """Traced state of one CMA-ES run (all arrays; vmappable).

    mean [D] distribution mean m (genotype space); sigma [] step size; C [D, D]
    covariance; B [D, D] eigenvectors of C (columns); eigvals_sqrt [D] = sqrt(eig C);
    p_sigma, p_c [D] evolution paths; gen [] generations in this restart; eigen_gen []
    generation of the last eigendecomposition; popsize [] active lam (<= P); lower,
    upper [D] bounds (inf = none); population [P, D] genotypes of the last ``ask``;
    num_reeval [] active re-evaluated rows (UH); noise_s [] smoothed rank-change measure;
    uh_evals [] UH's continuous evaluation multiplier t_eval, uh_num_evals [] = round(
    t_eval), the number of evaluations to average per candidate in the next generation;
    best_x [D] best-ever phenotype, best_geno [D] its genotype, best_f [] its value;
    best_f_restart [] best value of this restart; evals [] evaluations so far (all
    restarts), generations [] generations so far (all restarts); restarts [] number of
    restarts done; x0 [D], sigma0 [] the initial point and step size; hist_best,
    hist_median [H] ring buffers of per-generation best / median f of this restart;
    stop [] bitmask of triggered stop criteria (``STOP_*``), set by ``tell``;
    evals_large, evals_small [] BIPOP budgets; large_popsize [] lam of the last large run.
    """

    mean: jax.Array
    sigma: jax.Array
    C: jax.Array
    B: jax.Array
    eigvals_sqrt: jax.Array
    p_sigma: jax.Array
    p_c: jax.Array
    gen: jax.Array
    eigen_gen: jax.Array
    popsize: jax.Array
    lower: jax.Array
    upper: jax.Array
    population: jax.Array
    num_reeval: jax.Array
    noise_s: jax.Array
    uh_evals: jax.Array
    uh_num_evals: jax.Array
    best_x: jax.Array
    best_geno: jax.Array
    best_f: jax.Array
    best_f_restart: jax.Array
    evals: jax.Array
    generations: jax.Array
    restarts: jax.Array
    x0: jax.Array
    sigma0: jax.Array
    hist_best: jax.Array
    hist_median: jax.Array
    stop: jax.Array
    evals_large: jax.Array
    evals_small: jax.Array
    large_popsize: jax.Array


# --- strategy parameters (tutorial Table 1), traced in lam ------------------------------

def _strategy_params(config: CMAESConfig, lam, dtype, P: int | None = None):
    """Weights [P] (by rank, zero beyond lam) and the scalar constants for population lam.

    Tutorial Table 1 / eqs. (49)-(58): w'_i = ln((lam + 1) / 2) - ln i, mu = floor(lam/2),
    positive weights normalised to sum 1, negative ones scaled by
    min(alpha_mu^-, alpha_mueff^-, alpha_posdef^-) / sum |w'^-|.
    """
    n = float(config.dim)
    P = config.pmax if P is None else P
    lam_f = lam.astype(dtype)
    i = jnp.arange(1, P + 1, dtype=dtype)
    in_pop = i <= lam_f
    wp = jnp.where(in_pop, jnp.log((lam_f + 1.0) / 2.0) - jnp.log(i), 0.0)
    mu = jnp.floor(lam_f / 2.0)
    pos = i <= mu
    neg = in_pop & ~pos
    w_pos = jnp.where(pos, wp, 0.0)
    w_neg = jnp.where(neg, wp, 0.0)
    s_pos = jnp.sum(w_pos)
    mueff = s_pos ** 2 / jnp.sum(w_pos ** 2)
    s_neg2 = jnp.sum(w_neg ** 2)
    mueff_neg = jnp.sum(w_neg) ** 2 / jnp.maximum(s_neg2, 1e-30)

    c_sigma = (mueff + 2.0) / (n + mueff + 5.0)
    d_sigma = 1.0 + 2.0 * jnp.maximum(0.0, jnp.sqrt((mueff - 1.0) / (n + 1.0)) - 1.0) + c_sigma
    c_c = (4.0 + mueff / n) / (n + 4.0 + 2.0 * mueff / n)
    alpha_cov = 2.0
    c1 = alpha_cov / ((n + 1.3) ** 2 + mueff)
    cmu = jnp.minimum(1.0 - c1,
                      alpha_cov * (mueff - 2.0 + 1.0 / mueff) / ((n + 2.0) ** 2 + alpha_cov * mueff / 2.0))
    if config.active:
        alpha_mu_neg = 1.0 + c1 / cmu
        alpha_mueff_neg = 1.0 + 2.0 * mueff_neg / (mueff + 2.0)
        alpha_posdef_neg = (1.0 - c1 - cmu) / (n * cmu)
        scale_neg = jnp.minimum(jnp.minimum(alpha_mu_neg, alpha_mueff_neg), alpha_posdef_neg)
        weights = w_pos / s_pos + w_neg * scale_neg / jnp.maximum(jnp.sum(jnp.abs(w_neg)), 1e-30)
    else:
        weights = w_pos / s_pos
    chi_n = math.sqrt(n) * (1.0 - 1.0 / (4.0 * n) + 1.0 / (21.0 * n * n))
    return dict(weights=weights.astype(dtype), mueff=mueff, c_sigma=c_sigma, d_sigma=d_sigma,
                c_c=c_c, c1=c1, cmu=cmu, chi_n=chi_n, mu=mu)


# --- bounds transformation -------------------------------------------------------------

def to_bounds(x, lower, upper):
    """Phenotype in [lower, upper] of genotype ``x`` [..., D] (lin-quad periodic map).

    Identity on [l + a_l, u - a_u], quadratic on the margins, reflected periodically
    outside (period 2 (u - l + a_l + a_u)), where a_l = min((u - l) / 2,
    0.05 max(|l|, 1)) and a_u likewise; infinite bounds leave the coordinate as it is.
    """
    finite = jnp.isfinite(lower) & jnp.isfinite(upper)
    lo = jnp.where(finite, lower, -1.0)
    up = jnp.where(finite, upper, 1.0)
    al = jnp.minimum((up - lo) / 2.0, 0.05 * jnp.maximum(jnp.abs(lo), 1.0))
    au = jnp.minimum((up - lo) / 2.0, 0.05 * jnp.maximum(jnp.abs(up), 1.0))
    # shift into one period [lo - al, lo - al + 2 (up - lo + al + au)) and reflect
    width = up - lo + al + au
    t = jnp.mod(x - (lo - al), 2.0 * width)
    t = jnp.where(t > width, 2.0 * width - t, t)
    y = lo - al + t  # now in [lo - al, up + au]
    y = jnp.where(y < lo + al, lo + (y - (lo - al)) ** 2 / (4.0 * al), y)
    y = jnp.where(y > up - au, up - (y - (up + au)) ** 2 / (4.0 * au), y)
    return jnp.where(finite, y, x)


# --- init / ask / tell -----------------------------------------------------------------

@full_precision
def init(x0, sigma0, config: CMAESConfig, lower=None, upper=None,
         capacity: int | None = None) -> CMAESState:
    """Initial state: mean x0 [D], step size sigma0 [], C = I, zero paths.

    ``capacity`` (static, default ``config.max_popsize``) is P, the number of rows of
    the population array; the active population size lam0 must fit in it.

    ``lower`` / ``upper`` [D] or scalars give box bounds (default none). x0 is the
    *phenotype* start point; with bounds it must lie inside the box (checked when
    concrete) and is used as the genotype too (the transformation is the identity in
    the interior).
    """
    config.validate()
    x0 = jnp.asarray(x0)
    if not jnp.issubdtype(x0.dtype, jnp.floating):
        x0 = x0.astype(jnp.result_type(float))
    dtype = x0.dtype
    D = config.dim
    check(x0.shape == (D,), f"x0 must have shape ({D},), got {tuple(x0.shape)}")
    lower = jnp.full((D,), -jnp.inf, dtype) if lower is None else jnp.broadcast_to(
        jnp.asarray(lower, dtype), (D,))
    upper = jnp.full((D,), jnp.inf, dtype) if upper is None else jnp.broadcast_to(
        jnp.asarray(upper, dtype), (D,))
    P, H = (config.pmax if capacity is None else int(capacity)), config.hcap
    check(P >= config.lam0, f"capacity {P} is below the population size {config.lam0}")
    lam = jnp.asarray(config.lam0, jnp.int32)
    zero_i = jnp.asarray(0, jnp.int32)
    inf = jnp.asarray(jnp.inf, dtype)
    if not isinstance(sigma0, jax.core.Tracer):  # checked when concrete
        check(bool(np.all(np.asarray(sigma0) > 0)), f"sigma0 must be > 0, got {sigma0}")
    sigma0 = jnp.asarray(sigma0, dtype)
    return CMAESState(
        mean=x0, sigma=sigma0, C=jnp.eye(D, dtype=dtype), B=jnp.eye(D, dtype=dtype),
        eigvals_sqrt=jnp.ones((D,), dtype), p_sigma=jnp.zeros((D,), dtype),
        p_c=jnp.zeros((D,), dtype), gen=zero_i, eigen_gen=zero_i, popsize=lam,
        lower=lower, upper=upper, population=jnp.broadcast_to(x0, (P, D)),
        num_reeval=zero_i, noise_s=jnp.asarray(0.0, dtype), uh_evals=jnp.asarray(1.0, dtype),
        uh_num_evals=jnp.asarray(1, jnp.int32), best_x=to_bounds(x0, lower, upper),
        best_geno=x0, best_f=inf, best_f_restart=inf, evals=zero_i, generations=zero_i,
        restarts=zero_i, x0=x0, sigma0=sigma0, hist_best=jnp.full((H,), jnp.inf, dtype),
        hist_median=jnp.full((H,), jnp.inf, dtype), stop=zero_i, evals_large=zero_i,
        evals_small=zero_i, large_popsize=lam)


@full_precision
def ask(key, state: CMAESState, config: CMAESConfig):
    """Sample a population: returns (X [P, D] phenotypes to evaluate, new state).

    x_k = m + sigma B (d * z_k), z_k ~ N(0, I) (tutorial eqs. 38-40). Rows >= popsize are
    inactive (their fitness is ignored by ``tell``). With ``elitism`` the last active row
    is the best-ever genotype. With ``uncertainty`` the first ``state.num_reeval`` rows
    (<= R) are to be evaluated a second time and passed to ``tell`` as
    ``fitness_reeval`` [R].
    """
    P, D = state.population.shape[0], config.dim
    key_z, key_reev = jax.random.split(key)
    dtype = state.mean.dtype
    z = jax.random.normal(key_z, (P, D), dtype)
    y = (z * state.eigvals_sqrt) @ state.B.T
    X = state.mean + state.sigma * y
    if config.elitism:
        row = state.popsize - 1
        inject = jnp.isfinite(state.best_f)
        X = X.at[row].set(jnp.where(inject, state.best_geno, X[row]))
    num_reeval = jnp.asarray(0, jnp.int32)
    if config.uncertainty:
        lam_f = state.popsize.astype(dtype)
        r = jnp.maximum(config.uh_rate, 2.0 / lam_f) * lam_f
        frac = r - jnp.floor(r)
        extra = jax.random.uniform(key_reev, (), dtype) < frac
        num_reeval = jnp.clip(jnp.floor(r).astype(jnp.int32) + extra.astype(jnp.int32),
                              1, config.rcap_for(P)).astype(jnp.int32)
        num_reeval = jnp.minimum(num_reeval, state.popsize)
    state = state.replace(population=X, num_reeval=num_reeval)
    if not config.bounded:
        return X, state
    return to_bounds(X, state.lower, state.upper), state


def _ranks(values):
    """0-based ranks of ``values`` [K] (ties broken by position)."""
    order = jnp.argsort(values, stable=True)
    return jnp.zeros(values.shape, jnp.int32).at[order].set(jnp.arange(values.shape[0], dtype=jnp.int32))


def rank_change(fitness, fitness_reeval, active, reev_mask, theta):
    """UH-CMA-ES rank-change measure s (Hansen et al. 2009, eq. 2 and Alg. 1).

    fitness [P] first evaluations (inf where inactive), fitness_reeval [P] second
    evaluations (equal to ``fitness`` where not re-evaluated), reev_mask [P] the
    re-evaluated rows. Ranks are taken in the joint list of the 2 lam values; for each
    re-evaluated member, Delta = |r_new - r_old| - 1 and s_i = 2 Delta - lim(r_new) -
    lim(r_old), lim(R) = the theta/2 percentile of |{1, ..., 2 lam - 1} - R|. Returns s =
    mean of s_i (positive: the noise changes ranks more than chance allows).
    """
    P = fitness.shape[0]
    lam = jnp.sum(active)
    big = jnp.where(active, 0.0, jnp.inf)
    joint = jnp.concatenate([fitness + big, fitness_reeval + big])
    ranks = _ranks(joint) + 1  # 1-based; inactive entries rank last
    r_old, r_new = ranks[:P], ranks[P:]
    diff = r_new - r_old
    delta = jnp.abs(diff) - 1  # the other value of the pair always sits between
    # lim: theta/2-percentile of |k - R'|, k = 1..2 lam - 1, R' = R - 1[R > other]
    k = jnp.arange(1, 2 * P, dtype=fitness.dtype)
    valid_k = k <= (2 * lam - 1)

    def lim(r, other):
        rr = (r - (r > other).astype(r.dtype)).astype(fitness.dtype)
        d = jnp.where(valid_k, jnp.abs(k - rr), jnp.inf)
        d = jnp.sort(d)
        m = (2 * lam - 1).astype(fitness.dtype)
        # linear-interpolation percentile at q = theta * 50 % of m values
        pos = jnp.clip(theta / 2.0 * (m - 1.0), 0.0, m - 1.0)
        lo = jnp.floor(pos).astype(jnp.int32)
        hi = jnp.minimum(lo + 1, (m - 1).astype(jnp.int32))
        return d[lo] + (pos - lo) * (d[hi] - d[lo])

    lims = jax.vmap(lambda a, b: lim(a, b) + lim(b, a))(r_new, r_old)
    s_i = 2.0 * delta.astype(fitness.dtype) - lims
    n_re = jnp.maximum(jnp.sum(reev_mask), 1)
    return jnp.sum(jnp.where(reev_mask, s_i, 0.0)) / n_re


@full_precision
def tell(state: CMAESState, fitness, config: CMAESConfig, fitness_reeval=None) -> CMAESState:
    """Update the distribution from ``fitness`` [P] of the last ``ask`` (minimisation).

    Implements tutorial eqs. (41)-(48) with the active update (eq. 46-47): sort, mean
    update, cumulative step-size adaptation, covariance update with rank-one and
    rank-mu terms, then (lazily) the eigendecomposition. Rows >= popsize are ignored;
    NaN fitness counts as +inf. ``fitness_reeval`` [R] (UH only): second evaluations of
    the first rows; re-evaluated members are ranked by the mean of both values and the
    rank-change measure adapts sigma. Also updates best-ever, evaluation counts, the f
    history and the stop bitmask.
    """
    D, H = config.dim, config.hcap
    P = state.population.shape[0]
    dtype = state.mean.dtype
    lam = state.popsize
    rows = jnp.arange(P)
    active = rows < lam
    fitness = jnp.asarray(fitness, dtype)
    fit = jnp.where(active, jnp.where(jnp.isnan(fitness), jnp.inf, fitness), jnp.inf)
    n_evals = lam
    s_now = jnp.asarray(0.0, dtype)
    if config.uncertainty and fitness_reeval is not None:
        R = config.rcap_for(P)
        fr = jnp.asarray(fitness_reeval, dtype)
        fr = jnp.where(jnp.isnan(fr), jnp.inf, fr)
        reev = (rows < state.num_reeval) & active
        fr_full = jnp.where(reev, jnp.pad(fr, (0, P - R)), fit)
        s_now = rank_change(fit, fr_full, active, reev, config.uh_theta)
        fit = jnp.where(reev, 0.5 * (fit + fr_full), fit)
        n_evals = (lam + state.num_reeval) * state.uh_num_evals

    sp = _strategy_params(config, lam, dtype, P)
    w = sp["weights"]
    order = jnp.argsort(fit, stable=True)
    f_sorted = fit[order]
    m, sigma = state.mean, state.sigma
    y = (state.population - m) / sigma                     # eq. (41): y_i = (x_i - m) / sigma
    inv_sqrt_C = (state.B / state.eigvals_sqrt) @ state.B.T  # C^{-1/2} = B D^{-1} B^T
    if config.elitism:
        # Injected solution: clip the Mahalanobis length to sqrt(D) + 2 D / (D + 2)
        row = lam - 1
        cy = math.sqrt(D) + 2.0 * D / (D + 2.0)
        y_inj = y[row]
        norm = jnp.linalg.norm(inv_sqrt_C @ y_inj)
        y_inj = y_inj * jnp.minimum(1.0, cy / jnp.maximum(norm, 1e-30))
        y = y.at[row].set(jnp.where(jnp.isfinite(state.best_f), y_inj, y[row]))
    y_sorted = y[order]
    w_pos = jnp.maximum(w, 0.0)
    y_w = w_pos @ y_sorted                                  # eq. (41): <y>_w
    mean = m + 1.0 * sigma * y_w                            # eq. (42), c_m = 1
    c_s, d_s, c_c, c1, cmu, mueff = (sp[k] for k in ("c_sigma", "d_sigma", "c_c", "c1", "cmu", "mueff"))
    chi_n = sp["chi_n"]
    p_sigma = (1.0 - c_s) * state.p_sigma + jnp.sqrt(c_s * (2.0 - c_s) * mueff) * (inv_sqrt_C @ y_w)  # (43)
    norm_ps = jnp.linalg.norm(p_sigma)
    g1 = (state.gen + 1).astype(dtype)
    h_sigma = (norm_ps / jnp.sqrt(1.0 - (1.0 - c_s) ** (2.0 * g1))
               < (1.4 + 2.0 / (D + 1.0)) * chi_n).astype(dtype)
    p_c = (1.0 - c_c) * state.p_c + h_sigma * jnp.sqrt(c_c * (2.0 - c_c) * mueff) * y_w  # (45)
    # eq. (46): w_i^o = w_i * (1 if w_i >= 0 else D / ||C^{-1/2} y_i||^2)
    mahal2 = jnp.sum((y_sorted @ inv_sqrt_C.T) ** 2, axis=1)
    w_o = jnp.where(w >= 0, w, w * D / jnp.maximum(mahal2, 1e-30))
    delta_h = (1.0 - h_sigma) * c_c * (2.0 - c_c)
    rank_mu = (y_sorted * w_o[:, None]).T @ y_sorted
    C = ((1.0 + c1 * delta_h - c1 - cmu * jnp.sum(w)) * state.C
         + c1 * jnp.outer(p_c, p_c) + cmu * rank_mu)        # eq. (47)
    C = 0.5 * (C + C.T)
    sigma = sigma * jnp.exp(c_s / d_s * (norm_ps / chi_n - 1.0))  # eq. (44)

    # UH-CMA-ES: smoothed rank change; increase sigma while noise dominates
    noise_s, uh_evals = state.noise_s, state.uh_evals
    if config.uncertainty and fitness_reeval is not None:
        noise_s = (1.0 - config.uh_cs) * noise_s + config.uh_cs * s_now
        alpha = config.uh_alpha if config.uh_alpha > 0 else 1.0 + 2.0 / (D + 10.0)
        if config.uh_treatment in ("sigma", "both"):
            sigma = jnp.where(noise_s > 0, sigma * alpha, sigma)
        if config.uh_treatment in ("evals", "both"):
            uh_evals = jnp.where(noise_s > 0, jnp.minimum(uh_evals * alpha, config.uh_max_evals),
                                 jnp.maximum(uh_evals * alpha ** -0.25, 1.0))
    uh_num_evals = jnp.clip(jnp.round(uh_evals), 1, max(config.uh_max_evals, 1)).astype(jnp.int32)

    # lazy eigendecomposition
    gen = state.gen + 1
    if config.eigen_every > 0:
        every = jnp.asarray(config.eigen_every, jnp.int32)
    else:
        # pycma's lazy gap: a new eigendecomposition once more than 0.5 / (D (c1 + cmu))
        # generations have passed since the last one
        gap = 0.5 / (D * (c1 + cmu))
        every = jnp.floor(gap).astype(jnp.int32) + 1
    do_eig = (gen - state.eigen_gen) >= every

    def eig(C):
        evals, B = jnp.linalg.eigh(C)
        evals = jnp.maximum(evals, jnp.finfo(dtype).tiny)
        return B, jnp.sqrt(evals)

    B, dsq = jax.lax.cond(do_eig, eig, lambda C: (state.B, state.eigvals_sqrt), C)
    eigen_gen = jnp.where(do_eig, gen, state.eigen_gen)

    # best-ever (phenotype) and bookkeeping
    i_best = order[0]
    f_best = f_sorted[0]
    better = f_best < state.best_f
    geno_best = state.population[i_best]
    best_geno = jnp.where(better, geno_best, state.best_geno)
    best_x = jnp.where(better, to_bounds(geno_best, state.lower, state.upper), state.best_x)
    best_f = jnp.minimum(f_best, state.best_f)
    f_median = f_sorted[jnp.maximum(lam // 2, 0)]
    slot = jnp.mod(state.gen, H)
    at_slot = jnp.arange(H) == slot  # a select, cheaper than a scatter under vmap
    hist_best = jnp.where(at_slot, f_best, state.hist_best)
    hist_median = jnp.where(at_slot, f_median, state.hist_median)

    new = state.replace(
        mean=mean, sigma=sigma, C=C, B=B, eigvals_sqrt=dsq, p_sigma=p_sigma, p_c=p_c,
        gen=gen, eigen_gen=eigen_gen, noise_s=noise_s, uh_evals=uh_evals,
        uh_num_evals=uh_num_evals, best_x=best_x, best_geno=best_geno,
        best_f=best_f, best_f_restart=jnp.minimum(f_best, state.best_f_restart),
        evals=state.evals + n_evals, generations=state.generations + 1,
        hist_best=hist_best, hist_median=hist_median)
    stop = _stop_criteria(new, config, f_sorted, lam, sp)
    return new.replace(stop=stop)


def _stop_criteria(state: CMAESState, config: CMAESConfig, f_sorted, lam, sp):
    """Bitmask of restart criteria after a ``tell`` (pycma / Hansen 2009 definitions)."""
    D, H = config.dim, config.hcap
    dtype = state.mean.dtype
    eps = jnp.finfo(dtype).eps
    gen = state.gen                      # generations done in this restart
    lam_f = lam.astype(dtype)
    ages = jnp.mod(gen - 1 - jnp.arange(H), H)  # age 0 = the latest generation
    filled = ages < gen
    stop = jnp.asarray(0, jnp.int32)

    def flag(cond, bit):
        return jnp.where(cond, bit, 0).astype(jnp.int32)

    # tolfun: range of this generation's values and of the best-f history of the last
    # 10 + ceil(30 D / lam) generations below tolfun (plus 10 eps |f| of rounding).
    L = 10 + jnp.ceil(30.0 * D / lam_f).astype(jnp.int32)
    recent = filled & (ages < L)
    hmax = jnp.max(jnp.where(recent, state.hist_best, -jnp.inf))
    hmin = jnp.min(jnp.where(recent, state.hist_best, jnp.inf))
    f_active_max = jnp.max(jnp.where(jnp.arange(f_sorted.shape[0]) < lam, f_sorted, -jnp.inf))
    cur_range = f_active_max - f_sorted[0]
    tol = config.tolfun + 10.0 * eps * jnp.abs(f_sorted[0])
    stop |= flag((gen >= L) & (cur_range <= tol) & (hmax - hmin <= tol), STOP_TOLFUN)
    stop |= flag((gen >= L) & (hmax - hmin <= config.tolfunhist + 10.0 * eps * jnp.abs(hmin)),
                 STOP_TOLFUNHIST)
    # tolx
    sd = state.sigma * jnp.sqrt(jnp.diag(state.C))
    stop |= flag(jnp.all(sd < config.tolx) & jnp.all(state.sigma * jnp.abs(state.p_c) < config.tolx),
                 STOP_TOLX)
    # condition number of C
    tolcond = min(config.tolcondition, 10.0 / float(jnp.finfo(dtype).eps))
    dmax, dmin = jnp.max(state.eigvals_sqrt), jnp.min(state.eigvals_sqrt)
    stop |= flag((dmax / dmin) ** 2 > tolcond, STOP_CONDITIONCOV)
    # no effect along a principal axis (cycled by generation) / in a coordinate
    i_ax = jnp.mod(gen, D)
    step = 0.1 * state.sigma * state.eigvals_sqrt[i_ax] * state.B[:, i_ax]
    ne = config.noeffect if config.noeffect is not None else (1.0 if dtype == jnp.float64 else 10.0)
    stop |= flag(jnp.all(state.mean + ne * step == state.mean), STOP_NOEFFECTAXIS)
    stop |= flag(jnp.any(state.mean + ne * 0.2 * sd == state.mean), STOP_NOEFFECTCOORD)
    # stagnation: medians of the 20 newest vs 20 oldest of a window of
    # W = 120 + 30 D / lam + 0.2 gen generations (<= H), best and median histories
    if config.stagnation:
        W = jnp.minimum(120 + jnp.ceil(30.0 * D / lam_f).astype(jnp.int32) + gen // 5, H)
        k = jnp.arange(20)
        new_idx = jnp.mod(gen - 1 - k, H)
        old_idx = jnp.mod(gen - W + k, H)

        def med(a, idx):
            # upper median of 20 without a sort: the smallest v with #{x <= v} >= 11
            v = a[idx]
            count = jnp.sum(v[None, :] <= v[:, None], axis=1)
            return jnp.min(jnp.where(count >= 11, v, jnp.inf))

        def stagnated(_):
            return ((med(state.hist_best, new_idx) >= med(state.hist_best, old_idx))
                    & (med(state.hist_median, new_idx) >= med(state.hist_median, old_idx)))

        # checked every 10th generation (the sorts are the costly part of a generation)
        check_now = (gen >= W) & (gen > D * (5 + 100 / lam_f)) & (jnp.mod(gen, 10) == 0)
        stag = jax.lax.cond(check_now, stagnated, lambda _: jnp.asarray(False), None)
        stop |= flag(stag, STOP_STAGNATION)
    # maxiter per restart
    maxiter = 100.0 + 150.0 * (D + 3.0) ** 2 / jnp.sqrt(lam_f)
    stop |= flag(gen.astype(dtype) > maxiter, STOP_MAXITER)
    stop |= flag(state.sigma * dmax > config.tolupsigma * state.sigma0, STOP_TOLUPSIGMA)
    finite = jnp.all(jnp.isfinite(state.C)) & jnp.all(jnp.isfinite(state.mean)) & jnp.isfinite(state.sigma)
    stop |= flag(~finite, STOP_NONFINITE)
    return stop

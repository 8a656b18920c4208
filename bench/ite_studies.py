"""Four hypotheses about IT&E's 90 % criterion, measured (studies, not timing benchmarks), and
what the map's gaits ask of the servos and of the contact solver.

``servo``: does servo strength decide it?

The hypothesis (docs/ite_findings.md, "Servo strength"): the hexapod's servos are as weak as
the real MX-28 (kp 10 N m/rad, about 2.5 N m at a 0.25 rad error), so a robot that loses a leg
also loses 10 % of its weight and can walk faster than it did on six legs; a prior built on six
legs cannot rank such a gait first. Stiffer servos (the DART simulation of the later IT&E
code, resibots/hexapod_simu, drives velocity servos with a 30 N m effort limit) should remove
that effect.

For each KP:KV pair this script swaps the servo gains of ``hexapod.xml`` (every other line
unchanged), builds a map with the shipped map's recipe (``map-elites``, 32,768 native
evaluations, batch 256) and runs ``jaxmdrl ite`` on all six single-leg removals, writing the
command's own JSON files to OUT (``ite_tally.py OUT/*_ite.json`` tabulates them). ``--sensitivity``
instead prints, per pair, the share of valid episodes among 256 random gaits and how far a
1 % longer tibia moves the 5-s distance of the 50 best (a measure of how chaotic the gaits are).
``--torque-limit NM`` builds the map of a robot whose servos saturate at NM, as the real
MX-28's do near 2.5 N m: each actuator's stiffness term is clamped by ``forcerange`` and kv
becomes the joints' passive damping, so MJX and MuJoCo C still agree (64 random gaits at
2.5 N m: a median 1.4e-7 m apart after 5 s; 2.2e-7 m with the XML).

``oracle``: is the oracle (the map's best gait on the damaged robot) luck? For each single-leg
removal it replays the 30 best gaits of a map on the damaged robot with every tibia 1 % shorter
and 1 % longer, and prints whether the oracle gait stays the best and how many of the 90 %
band stay in it (the map's oracle table is used when it has one, as the shipped map does).

``legs``: would the original's leg-collision rule (a gait whose legs touch scores 0) change
the map? This model has no leg-leg contacts, so for a map's 300 best gaits, 300 random ones
and each damage's 90 % band it replays the gait on the intact robot in MuJoCo C and prints the
smallest distance between the femur, tibia and foot geoms of neighbouring legs (every 2nd
step, as the original samples contacts; capped at 5 cm).

``robust``: would a prior that prefers gaits robust to small physical changes rank the bands
higher? It replays every gait of a map on the intact robot DRAWS times, each time with every
servo's strength x U(0.8, 1.2) and every tibia x U(0.97, 1.03) (``--backend``, with the
map's physics), prints the
first band gait's prior rank for the nominal prior and for the mean and the minimum over the
draws, and runs ``jaxmdrl ite`` on the map whose fitness is the mean (the same gaits, so the
same oracle tables), writing its JSON to OUT.

    python bench/ite_studies.py servo --out DIR [--seed 0] [--evals 32768] 20:2 30:3
    python bench/ite_studies.py servo --sensitivity 10:1 20:2 30:3 50:5 100:5
    python bench/ite_studies.py servo --out DIR --torque-limit 2.5 [--seed 1] 10:1
    python bench/ite_studies.py oracle [MAP.npz]
    python bench/ite_studies.py legs [MAP.npz]
    python bench/ite_studies.py forces [--max-torque 2.5] [MAP.npz]
    python bench/ite_studies.py solver [--backend mjx] [--map MAP.npz] [1:4 2:4 3:4]
    python bench/ite_studies.py robust --out DIR [--draws 4] [--backend mjx] [MAP.npz]
    python bench/ite_studies.py robust --build --out DIR [--draws 4] [--evals 262144]
                                       [--batch 4096] [--seed 0]

``forces``: how much torque do the map's gaits take from the servos, which have no
``forcerange``? For the map's 50 best gaits and 150 random ones it replays each on the intact
robot in MuJoCo C and prints the largest servo force of the episode (``actuator_force``,
kp (ctrl - q) - kv qdot) and the share of steps in which some servo exceeds 2.5 N m (about the
MX-28's stall torque). Measured on the shipped map (2-core CPU, 2026-12-23, about 1 minute):
the 50 best peak at a median 6.5 N m (max 7.9) and exceed 2.5 N m in a median 10 % of the
steps; 150 random gaits 6.6 N m and 8 %. ``--max-torque NM`` also replays each gait with
every servo's stiffness term held within NM (``hexapod.servo_torque_limit``, the rule of
``hexapod.brax_env(max_torque=...)``) and prints how much of its distance it keeps. With
2.5 N m (2026-12-24, 7 s): all 200 stay upright; the 50 best keep a median 77 % (quartiles
67-88 %), the best 0.614 m against 0.678 m, rank correlation with the unlimited distances
0.43 (random gaits: 77 %, 0.82).

``solver``: how few Newton iterations does the hexapod stand? brax's ant runs 1 Newton
iteration and 4 line-search steps per physics step, which makes its step cheap
(``bench/brax_ppo.py``); the hexapod's XML asks for 4 / 6, its GPU preset
(``hexapod.FAST_PHYSICS``) for 3 / 4. For each ITERATIONS:LS pair it plays the map's 300 best
and 300 random gaits on the intact robot (native MuJoCo, or ``--backend mjx``) and prints how
many stay valid and how far their 5-s distance moves from the XML's settings.
Measured on the shipped map (2-core CPU, 2026-12-24, 9 s a setting): with 1 Newton
iteration no gait survives (0 of 600 valid, native and MJX alike; MuJoCo C reports an
unstable QACC), also with 50 line-search steps; with 2, 91 % of the best and 95 % of the
random gaits stay valid and the distance moves by a median 12.6 / 8.3 cm (rank correlation
0.25 / 0.62); with 3 / 4, all 600 stay valid, 1.8 / 1.1 cm (0.82 / 0.99). The hexapod's
stiff position servos at a 0.015 s step need the iterations that the ant's torque motors at
0.01 s do without.

``robust --build`` (MJX, a GPU) builds the maps instead of re-ranking one: for a seed, a map
with the command's own recipe (iso+line-DD, ``--physics fast``) and one whose every gait is
scored on DRAWS fixed perturbed robots (mean distance, mean duty factors, valid only if all
are), with the same seed, budget of gaits and batch; then ``jaxmdrl ite`` on both.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from jaxmdrl.envs import hexapod  # noqa: E402

SHIPPED_SERVO = '<position kp="10" kv="1.0"/>'


SHIPPED_JOINT = '<joint armature="0.003" damping="0.0"/>'


def use_servo(kp: float, kv: float, folder: str, torque_limit: float | None = None) -> str:
    """Point the hexapod module at a copy of its XML with the servo gains (kp, kv). Call it
    once per process, before anything loads the model (the models are cached).

    ``torque_limit`` [N m]: a servo that saturates like a DC motor, in both backends alike.
    The actuator keeps only its stiffness term, clamped by ``forcerange`` (kp (target -
    angle) within +-limit), and kv moves to the joints as passive damping (the back-EMF, on
    top of the limit). A clamped actuator's own kv term would make MJX and MuJoCo C part
    (hexapod.xml says why); as passive damping both integrate it implicitly."""
    with open(hexapod.XML_PATH) as f:
        text = f.read()
    for default in (SHIPPED_SERVO, SHIPPED_JOINT):
        if default not in text:
            raise SystemExit(f"ite_studies: {default!r} not found in hexapod.xml; "
                             "update SHIPPED_SERVO / SHIPPED_JOINT to the XML's defaults")
    if torque_limit is None:
        name, servo = f"hexapod_kp{kp:g}_kv{kv:g}", f'<position kp="{kp:g}" kv="{kv:g}"/>'
    else:
        name = f"hexapod_kp{kp:g}_kv{kv:g}_limit{torque_limit:g}"
        servo = (f'<position kp="{kp:g}" kv="0" '
                 f'forcerange="{-torque_limit:g} {torque_limit:g}"/>')
        text = text.replace(SHIPPED_JOINT, f'<joint armature="0.003" damping="{kv:g}"/>')
    path = os.path.join(folder, name + ".xml")
    with open(path, "w") as f:
        f.write(text.replace(SHIPPED_SERVO, servo))
    hexapod.XML_PATH = path
    return path


def sensitivity(kp: float, kv: float) -> str:
    import jax
    import jax.numpy as jnp

    g = np.asarray(hexapod.random_genotypes(jax.random.key(0), 256))
    base = hexapod.evaluate_outcome(g, "none", backend="native")
    longer = hexapod.intact().replace(tibia_scale=jnp.full(6, 1.01, jnp.float32))
    moved = hexapod.evaluate_outcome(g, longer, backend="native")
    f0, f1 = np.asarray(base.forward), np.asarray(moved.forward)
    top = np.argsort(-np.where(np.asarray(base.valid), f0, -np.inf))[:50]
    return (f"kp {kp:g} kv {kv:g}: valid {np.mean(base.valid):.0%}, best random gait "
            f"{f0[top[0]]:.2f} m, 1 % tibia moves the 50 best by a median "
            f"{100 * np.median(np.abs(f1[top] - f0[top])):.2f} cm")


def _oracle_table(map_path: str):
    """The map's native oracle tables ``{"leg-k": [C]}`` (``X_map.npz`` -> ``X_oracle.npz``,
    as the shipped map has, read by ``ite.load_oracle_cache``), or None."""
    from jaxmdrl import qd
    from jaxmdrl.methods import ite

    table = map_path.replace("_map.npz", "_oracle.npz")
    if table == map_path:
        return None
    state, meta, _ = qd.load_archive(map_path)
    tables = ite.load_oracle_cache(table, state.archive, "native",
                                   float(meta.get("episode_s", 5.0)))
    return tables or None


def oracle_robustness(map_path: str, top: int = 30) -> None:
    import jax.numpy as jnp

    m = np.load(map_path)
    filled = np.flatnonzero(np.isfinite(m["fitness"]))
    oracle = _oracle_table(map_path)
    for leg in range(hexapod.N_LEGS):
        name = f"leg-{leg}"
        if oracle is not None:
            dist = oracle[name][filled]
        else:
            dist = np.asarray(hexapod.evaluate_outcome(m["genotypes"][filled], name,
                                                       backend="native").forward)
        best = filled[np.argsort(-dist)[:top]]       # nominal order: the oracle gait first
        runs = []
        for s in (0.99, 1.0, 1.01):
            d = hexapod.remove_leg(leg).replace(tibia_scale=jnp.full(6, s, jnp.float32))
            runs.append(np.asarray(hexapod.evaluate_outcome(m["genotypes"][best], d,
                                                            backend="native").forward))
        R = np.stack(runs)                            # [3 tibia scales, top]
        band = [R[i] >= 0.9 * R[i].max() for i in range(3)]
        moved = np.median(np.abs(R[[0, 2]] - R[1]), axis=1)
        print(f"{name}: oracle {R[1].max():.3f} m; the oracle gait / the best at tibia x0.99, "
              f"x1.01: {R[0, 0] / R[0].max():.2f}, {R[2, 0] / R[2].max():.2f}; band "
              f"{band[1].sum()}, of which {np.sum(band[0] & band[1] & band[2])} stay in it at "
              f"both; the {top} best move by a median {100 * moved[0]:.1f} / "
              f"{100 * moved[1]:.1f} cm", flush=True)


def perturbed_robots(rng: np.random.Generator, n: int) -> hexapod.Damage:
    """n slightly changed intact robots: every servo's strength x U(0.8, 1.2), every tibia
    x U(0.97, 1.03)."""
    import jax.numpy as jnp

    legs, joints = hexapod.N_LEGS, 3 * hexapod.N_LEGS
    return hexapod.Damage(leg_removed=jnp.zeros((n, legs)),
                          tibia_scale=jnp.asarray(rng.uniform(0.97, 1.03, (n, legs)), jnp.float32),
                          joint_gain=jnp.asarray(rng.uniform(0.8, 1.2, (n, joints)), jnp.float32),
                          joint_locked=jnp.zeros((n, joints)))


def robust_prior(map_path: str, out: str, draws: int = 4, seed: int = 0,
                 backend: str = "native") -> int:
    from jaxmdrl import cli, qd
    from jaxmdrl.methods import ite

    m = dict(np.load(map_path))
    filled = np.flatnonzero(np.isfinite(m["fitness"]))
    g, B = m["genotypes"][filled], filled.size
    state, meta, _ = qd.load_archive(map_path)
    physics = meta.get("physics", "default")
    oracle = _oracle_table(map_path) if backend == "native" else None
    if oracle is None:   # the map's own cache (MAP.oracle.npz), as `jaxmdrl ite` writes it
        oracle = ite.load_oracle_cache(os.path.splitext(map_path)[0] + ".oracle.npz",
                                       state.archive, backend, 5.0) or None
    if oracle is None:
        names = [f"leg-{k}" for k in range(hexapod.N_LEGS)]
        oracle = dict(zip(names, ite.oracle_tables(state.archive, names, backend,
                                                   physics=physics)))
    rng = np.random.default_rng(seed)
    dist = np.zeros((draws, B))
    for k in range(draws):   # each gait on its own changed robot, a new one each draw
        fit, _, valid = hexapod.evaluate(g, perturbed_robots(rng, B), backend=backend,
                                         physics=physics)
        dist[k] = np.where(np.asarray(valid), np.asarray(fit), 0.0)
        corr = np.corrcoef(dist[k], m["fitness"][filled])[0, 1]
        print(f"draw {k}: corr with the map's fitness {corr:.3f}", flush=True)
    priors = {"map": m["fitness"][filled], "mean": dist.mean(0), "min": dist.min(0)}
    for label, prior in priors.items():
        ranks = [ite.prior_diagnostics(prior, oracle[f"leg-{leg}"][filled])
                 ["oracle_band_first_prior_rank"] for leg in range(hexapod.N_LEGS)]
        print(f"prior {label:>4}: first band gait's rank, legs 0..5: {ranks}", flush=True)
    os.makedirs(out, exist_ok=True)
    stem = os.path.join(out, f"robust_prior_{draws}")
    m["fitness"][filled] = dist.mean(0)   # the same gaits: the oracle tables still apply
    np.savez(stem + "_map.npz", **m)
    state, _, _ = qd.load_archive(stem + "_map.npz")
    ite.save_oracle_cache(stem + "_map.oracle.npz", state.archive, oracle, backend, 5.0)
    return cli.main(["ite", "--map", stem + "_map.npz", "--damage", "leg-0..leg-5",
                     "--seeds", "10", "--backend", backend, "--json", stem + "_ite.json"])


def robust_maps(out: str, draws: int, evals: int, batch: int, seed: int) -> int:
    import jax
    import jax.numpy as jnp

    from jaxmdrl import cli, qd
    from jaxmdrl.commands.map_elites import TASKS

    os.makedirs(out, exist_ok=True)
    spec, physics = TASKS["hexapod-duty"], "fast"
    stem = os.path.join(out, f"s{seed}_{evals}")
    common = ["--evals", str(evals), "--batch", str(batch), "--seed", str(seed),
              "--backend", "mjx", "--physics", physics, "--no-progress"]
    rc = cli.main(["map-elites", "--task", "hexapod-duty", *common,
                   "--out", stem + "_nominal.npz", "--json", stem + "_nominal_map.json"])
    if rc:
        return rc
    rng = np.random.default_rng(1000 + seed)
    pert = perturbed_robots(rng, draws)   # the same changed robots for every gait
    fn = hexapod.evaluate_fn(hexapod.physics_config(physics, episode_s=spec["episode_s"]),
                             batch_damage=True)

    def evaluate(genotypes):   # every gait on each of the fixed perturbed robots
        B = genotypes.shape[0]
        o = fn(jnp.tile(genotypes, (draws, 1)), jax.tree.map(lambda x: jnp.repeat(x, B, 0), pert))
        ok = o.valid.reshape(draws, B).all(0)
        dist = jnp.where(ok, o.forward.reshape(draws, B).mean(0), 0.0)
        return dist, o.duty.reshape(draws, B, -1).mean(0), ok

    tess = qd.grid_tessellation(spec["shape"], spec["low"], spec["high"])
    # the map-elites command's recipe: its variation defaults are MapElitesConfig's
    config = qd.MapElitesConfig(batch_size=batch, qd_offset=spec["qd_offset"])
    meta = {"task": "hexapod-duty", "episode_s": spec["episode_s"], "seed": seed,
            "backend": "mjx", "env_task": "duty", "physics": physics,
            "command": f"ite_studies robust --build --draws {draws} (seed {seed})"}
    res = qd.run_map_elites(jax.random.key(seed), qd.map_elites_init(tess, hexapod.GENOTYPE_DIM),
                            config, evaluate, max(1, -(-evals // batch)), chunk=20,
                            checkpoint=stem + "_robust.npz", progress=False, meta=meta)
    m = qd.archive_metrics(res.state.archive, spec["qd_offset"])
    cells = int(np.sum(np.asarray(res.state.archive.filled)))
    print(f"robust map: {int(res.state.evals)} gaits x {draws} robots, {cells} cells, "
          f"max fitness {float(m['max_fitness']):.3f}", flush=True)
    for kind in ("nominal", "robust"):
        print(f"--- IT&E on the {kind} map", flush=True)
        rc = cli.main(["ite", "--map", f"{stem}_{kind}.npz", "--damage", "leg-0..leg-5",
                       "--seeds", "10", "--backend", "mjx", "--no-progress",
                       "--json", f"{stem}_{kind}_ite.json"])
        if rc:
            return rc
    return 0


def _best_and_random(m, top: int, random: int) -> tuple[np.ndarray, dict]:
    """A map's valid cells by fitness, best first, and two groups of them: the ``top`` best
    and ``random`` drawn at random (seed 0)."""
    fit = np.where(np.isfinite(m["fitness"]), m["fitness"], -np.inf)
    order = np.argsort(-fit)[: int(np.isfinite(fit).sum())]
    return order, {f"{top} best": order[:top],
                   f"{random} random": np.random.default_rng(0).choice(
                       order, min(random, order.size), replace=False)}


@functools.cache
def _intact():
    """The model and start state of every evaluation (``rollout_spec``), with one MjData."""
    import mujoco

    spec = hexapod.rollout_spec()
    return spec, mujoco.MjData(spec.model)


def _replay_intact(genotype, on_step, max_torque: float | None = None) -> float:
    """Replay a gait on the intact robot in MuJoCo C from the evaluations' start state,
    calling ``on_step(t, model, data)`` after every physics step; returns the forward
    distance. ``max_torque`` [N m]: each servo's target is kept within reach of its joint so
    that its stiffness torque stays within the limit (``hexapod.servo_torque_limit``, the
    rule of ``hexapod.brax_env(max_torque=...)``)."""
    import jax.numpy as jnp
    import mujoco

    spec, data = _intact()
    model, (qpos0, qvel0) = spec.model, spec.initial_state()
    ctrl = np.asarray(hexapod.controls(jnp.asarray(genotype[None]), spec.nstep))[0]
    limit = None if max_torque is None else hexapod.servo_torque_limit(model, max_torque)
    mujoco.mj_resetData(model, data)
    data.qpos[:], data.qvel[:] = qpos0, qvel0
    for t in range(spec.nstep):
        data.ctrl[:] = ctrl[t] if limit is None else limit(data.qpos, ctrl[t])
        mujoco.mj_step(model, data)
        on_step(t, model, data)
    return float(data.qpos[0] - qpos0[0])


def leg_gaps(map_path: str, top: int = 300, cap: float = 0.05) -> None:
    import mujoco

    m = np.load(map_path)
    order, groups = _best_and_random(m, top, top)
    prior_rank = {int(c): r for r, c in enumerate(order)}
    oracle = _oracle_table(map_path)
    if oracle is not None:
        for leg in range(hexapod.N_LEGS):
            dist = oracle[f"leg-{leg}"][order]
            groups[f"leg-{leg} band"] = order[dist >= 0.9 * dist.max()]
    model = _intact()[0].model
    gid = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
    sides = [(0, 1), (1, 2), (3, 4), (4, 5)]   # neighbours along each side of the torso
    parts = ("femur", "tibia", "foot")
    pairs = [(gid(f"{p}{a}"), gid(f"{q}{b}")) for a, b in sides for p in parts for q in parts]
    fromto = np.zeros(6)

    def smallest_gap(genotype):
        gap = [cap]

        def on_step(t, model, data):
            if t % 2 == 0:
                for g1, g2 in pairs:
                    gap[0] = min(gap[0], mujoco.mj_geomDistance(model, data, g1, g2, cap,
                                                                fromto))

        forward = _replay_intact(genotype, on_step)
        return gap[0], forward

    for name, cells in groups.items():
        gaps, forward = np.array([smallest_gap(m["genotypes"][c]) for c in cells]).T
        if name.endswith("best"):   # the replay is the map's evaluation: same 5-s distance
            print(f"replay vs the map's distance: largest difference "
                  f"{100 * np.max(np.abs(forward - m['fitness'][cells])):.2f} cm")
        ranks = "" if "band" not in name else \
            f"; prior ranks {sorted(prior_rank[int(c)] for c in cells)}"
        print(f"{name}: {len(cells)} gaits, {np.sum(gaps < 0)} with touching legs, smallest gap "
              f"{100 * gaps.min():.1f} cm, median {100 * np.median(gaps):.1f} cm{ranks}",
              flush=True)


def _forces_of(genotype, stall: float, max_torque: float | None = None):
    """(forward distance, largest servo force, share of steps with a servo above ``stall``,
    whether the torso stayed upright) of one MuJoCo C replay on the intact robot."""
    spec = _intact()[0]
    step_max = np.empty(spec.nstep)   # the largest servo force of each step
    up = [True]
    cos_max = math.cos(hexapod.HexapodConfig().max_tilt)

    def on_step(t, model, data):
        step_max[t] = np.abs(data.actuator_force).max()
        # the evaluations' validity rule: finite, torso tilted less than max_tilt
        up[0] &= bool(np.isfinite(data.qpos).all()) and data.xmat[1, 8] > cos_max

    forward = _replay_intact(genotype, on_step, max_torque)
    return forward, step_max.max(), np.mean(step_max > stall), up[0]


def servo_forces(map_path: str, top: int = 50, random: int = 150, stall: float = 2.5,
                 max_torque: float | None = None) -> None:
    from scipy.stats import spearmanr

    m = np.load(map_path)
    for name, cells in _best_and_random(m, top, random)[1].items():
        free = np.array([_forces_of(m["genotypes"][c], stall)[:3] for c in cells])
        print(f"{name}: largest servo force median {np.median(free[:, 1]):.2f} N m, max "
              f"{np.max(free[:, 1]):.2f}; steps with a servo above {stall} N m: median "
              f"{100 * np.median(free[:, 2]):.0f} %", flush=True)
        if max_torque is None:
            continue
        lim = np.array([_forces_of(m["genotypes"][c], stall, max_torque) for c in cells])
        kept = lim[:, 0] / free[:, 0]
        print(f"  with servos limited to {max_torque} N m: {int(lim[:, 3].sum())} of "
              f"{len(cells)} stay upright; distance kept: median {100 * np.median(kept):.0f} % "
              f"(quartiles {100 * np.percentile(kept, 25):.0f}-"
              f"{100 * np.percentile(kept, 75):.0f} %), {100 * np.mean(kept >= 0.9):.0f} % of "
              f"the gaits keep >= 90 %; best {lim[:, 0].max():.3f} m against "
              f"{free[:, 0].max():.3f} m; rank correlation with the unlimited distance "
              f"{spearmanr(free[:, 0], lim[:, 0])[0]:.2f}; largest servo force median "
              f"{np.median(lim[:, 1]):.2f} N m (the damping term kv qdot comes on top of "
              f"the limited stiffness term)", flush=True)


def solver_iterations(map_path: str, settings, backend: str = "native", top: int = 300,
                      random: int = 300) -> None:
    """How few Newton iterations the hexapod stands: the map's ``top`` best and ``random``
    other gaits played on the intact robot with each ``(iterations, line-search
    iterations)`` of ``settings`` against the XML's own (4 / 6)."""
    from scipy.stats import spearmanr

    m = np.load(map_path)
    groups = _best_and_random(m, top, random)[1]
    cells = np.concatenate(list(groups.values()))
    genotypes = m["genotypes"][cells]

    def play(**solver):
        o = hexapod.evaluate_outcome(genotypes, None, backend=backend,
                                     config=hexapod.HexapodConfig(**solver))
        return np.asarray(o.forward, np.float64), np.asarray(o.valid, bool)

    ref, ref_valid = play()
    for it, ls in settings:
        dist, valid = play(solver_iterations=it, ls_iterations=ls)
        start = 0
        for name, c in groups.items():
            part = slice(start, start + c.size)
            start += c.size
            ok = valid[part] & ref_valid[part]
            moved = np.abs(dist[part] - ref[part])[ok]
            tail = (f"; the distance moves by a median {100 * np.median(moved):.1f} cm "
                    f"(90th percentile {100 * np.percentile(moved, 90):.1f} cm), rank "
                    f"correlation {spearmanr(ref[part][ok], dist[part][ok])[0]:.2f}"
                    if ok.sum() > 2 else "")
            print(f"Newton {it} / line search {ls}, {backend}, {name}: "
                  f"{int(valid[part].sum())} of {c.size} valid{tail}", flush=True)


def colon_pairs(texts, cast, valid, parser, message: str) -> list[tuple]:
    """``["A:B", ...]`` as ``[(cast(A), cast(B)), ...]``, each value ``valid``; otherwise
    ``parser.error(message)`` (one line, exit 2)."""
    try:
        pairs = [tuple(cast(v) for v in t.split(":")) for t in texts]
    except ValueError:
        parser.error(message)
    if not all(len(p) == 2 and all(valid(v) for v in p) for p in pairs):
        parser.error(message)
    return pairs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="study", required=True)
    sv = sub.add_parser("servo", help="maps and IT&E with other servo gains")
    sv.add_argument("pairs", nargs="+", help="KP:KV servo gains, e.g. 20:2")
    sv.add_argument("--out", help="folder for the maps and the JSON files")
    sv.add_argument("--seed", type=int, default=0)
    sv.add_argument("--evals", type=int, default=32768)
    sv.add_argument("--sensitivity", action="store_true")
    sv.add_argument("--torque-limit", type=float, default=None, metavar="NM",
                    help="servos that saturate at NM [N m] (forcerange on kp (target - "
                         "angle), kv as passive joint damping)")
    orc = sub.add_parser("oracle", help="is the damaged robot's best gait luck?")
    orc.add_argument("map", nargs="?", default=os.path.join(
        os.path.dirname(hexapod.__file__), "..", "data", "hexapod_map.npz"))
    lg = sub.add_parser("legs", help="do neighbouring legs ever touch?")
    lg.add_argument("map", nargs="?", default=orc.get_default("map"))
    fo = sub.add_parser("forces", help="how much torque do the map's gaits take?")
    fo.add_argument("map", nargs="?", default=orc.get_default("map"))
    fo.add_argument("--max-torque", type=float, default=None,
                    help="also replay each gait with its servos limited to this [N m]")
    so = sub.add_parser("solver", help="how few Newton iterations does the hexapod stand?")
    so.add_argument("settings", nargs="*", default=["1:4", "2:4", "3:4"],
                    help="ITERATIONS:LS_ITERATIONS pairs (default 1:4 2:4 3:4)")
    so.add_argument("--map", default=orc.get_default("map"))
    so.add_argument("--backend", choices=("native", "mjx"), default="native")
    rb = sub.add_parser("robust", help="a prior of gaits robust to small physical changes")
    rb.add_argument("map", nargs="?", default=orc.get_default("map"))
    rb.add_argument("--out", required=True, help="folder for the map and the ite JSON")
    rb.add_argument("--draws", type=int, default=4)
    rb.add_argument("--backend", choices=("native", "mjx"), default="native",
                    help="simulator of the replays (a map's oracle tables are per backend)")
    rb.add_argument("--build", action="store_true",
                    help="build a nominal and a robust map (MJX, fast physics) and compare")
    rb.add_argument("--evals", type=int, default=262144, help="--build: gaits per map")
    rb.add_argument("--batch", type=int, default=4096, help="--build: gaits per iteration")
    rb.add_argument("--seed", type=int, default=0)
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    if getattr(a, "map", None) is not None and not os.path.exists(a.map):
        ap.error(f"no map at {a.map}")
    if a.study == "solver":
        settings = colon_pairs(a.settings, int, lambda v: v >= 1, so,
                               "each setting is ITERATIONS:LS_ITERATIONS, two integers >= 1, "
                               "e.g. 3:4")
        solver_iterations(a.map, settings, a.backend)
        return 0
    if a.study in ("oracle", "legs", "robust", "forces"):
        if a.study == "robust":
            if a.draws < 1:
                rb.error("--draws must be >= 1")
            if a.build:
                return robust_maps(a.out, a.draws, a.evals, a.batch, a.seed)
            return robust_prior(a.map, a.out, a.draws, backend=a.backend)
        if a.study == "forces":
            if a.max_torque is not None and not a.max_torque > 0:
                fo.error(f"--max-torque must be > 0 N m, got {a.max_torque}")
            servo_forces(a.map, max_torque=a.max_torque)
            return 0
        {"oracle": oracle_robustness, "legs": leg_gaps}[a.study](a.map)
        return 0
    pairs = colon_pairs(a.pairs, float, lambda v: v > 0, sv,
                        "each pair is KP:KV with two positive numbers, e.g. 20:2")
    if not a.sensitivity and not a.out:
        sv.error("--out DIR is needed (or --sensitivity)")
    if a.torque_limit is not None and not a.torque_limit > 0:
        sv.error(f"--torque-limit must be > 0 N m, got {a.torque_limit}")
    if len(pairs) > 1:   # one process per pair: the hexapod model is cached per process
        rest = [x for x in argv if x not in a.pairs]
        for p in a.pairs:
            rc = subprocess.call([sys.executable, __file__, *rest, p])
            if rc:
                return rc
        return 0
    from jaxmdrl import cli

    folder = a.out or tempfile.mkdtemp()
    os.makedirs(folder, exist_ok=True)
    (kp, kv), = pairs
    use_servo(kp, kv, folder, a.torque_limit)
    if a.sensitivity:
        print(sensitivity(kp, kv), flush=True)
        return 0
    limit = "" if a.torque_limit is None else f"_limit{a.torque_limit:g}"
    stem = os.path.join(folder, f"servo_kp{kp:g}_kv{kv:g}{limit}_s{a.seed}_{a.evals}")
    if not os.path.exists(stem + "_map.npz"):
        rc = cli.main(["map-elites", "--task", "hexapod-duty", "--evals", str(a.evals),
                       "--batch", "256", "--seed", str(a.seed), "--backend", "native",
                       "--out", stem + "_map.npz", "--json", stem + "_map.json",
                       "--no-progress"])
        if rc:
            return rc
    return cli.main(["ite", "--map", stem + "_map.npz", "--damage", "leg-0..leg-5",
                     "--seeds", "10", "--json", stem + "_ite.json"])


if __name__ == "__main__":
    sys.exit(main())

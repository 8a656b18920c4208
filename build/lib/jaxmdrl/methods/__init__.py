"""jaxmdrl.methods: the seed systems, each a composition of building blocks and an env.

Import each directly: :mod:`jaxmdrl.methods.ite` (IT&E, map-based BO),
:mod:`jaxmdrl.methods.rte` (reset-free trial and error: GP-corrected repertoire + MCTS),
:mod:`jaxmdrl.methods.blackdrops` (GP dynamics + CMA-ES on sampled rollouts),
:mod:`jaxmdrl.methods.gpmi` (simulator with parameters as the GP mean),
:mod:`jaxmdrl.methods.pg` (finite differences, REINFORCE, eNAC) and
:mod:`jaxmdrl.methods.pgella` (lifelong PG with a shared basis).
"""

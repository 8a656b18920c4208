"""jaxmdrl: micro-data reinforcement learning for robots, as pure JAX functions.

Building blocks (no robotics inside): :mod:`jaxmdrl.gp`, :mod:`jaxmdrl.bo`,
:mod:`jaxmdrl.cmaes`, :mod:`jaxmdrl.qd`, :mod:`jaxmdrl.mcts`, :mod:`jaxmdrl.policies`.
Worlds: :mod:`jaxmdrl.envs`. Methods of the seed papers: :mod:`jaxmdrl.methods`.
Simulator-vs-measurement workflow: :mod:`jaxmdrl.discrepancy`. Running replicates
(devices, chunks with checkpoints): :mod:`jaxmdrl.parallel`, :mod:`jaxmdrl.replicates`.
"""

__version__ = "0.1.0"

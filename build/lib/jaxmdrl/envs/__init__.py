"""jaxmdrl.envs: the worlds, as MJCF models stepped by MuJoCo MJX (and native MuJoCo).

Each robot is its own module (import it directly): :mod:`jaxmdrl.envs.hexapod`,
:mod:`jaxmdrl.envs.cartpole`, :mod:`jaxmdrl.envs.pendubot`, :mod:`jaxmdrl.envs.diffdrive`,
:mod:`jaxmdrl.envs.unicycle`, :mod:`jaxmdrl.envs.wheeled`; the evaluation backends are in
:mod:`jaxmdrl.envs.backends`, the brax ``Env`` wrapper in :mod:`jaxmdrl.envs.brax_env`.
MJCF files live in ``jaxmdrl/envs/assets/``.
"""

from jaxmdrl.utils import quiet_import_mjx as _quiet_import_mjx

_quiet_import_mjx()

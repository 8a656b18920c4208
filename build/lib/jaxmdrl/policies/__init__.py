"""jaxmdrl.policies: bounded parameterised policies with flat parameter vectors.

Public: :class:`NNPolicy`, :class:`RBFPolicy`, :class:`LinearPolicy`, :func:`make_policy`,
:func:`gsat`.
"""

from jaxmdrl.policies._policies import LinearPolicy, NNPolicy, RBFPolicy, gsat, make_policy

__all__ = ["NNPolicy", "RBFPolicy", "LinearPolicy", "make_policy", "gsat"]

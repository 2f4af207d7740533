"""Property testing of sheaf operators for users: reusable checks and hypothesis strategies.

The checks (:mod:`sheafpolicy.testing.checks`) compare a :class:`~sheafpolicy.CellularSheaf`
with a dense reference built from its restriction maps and need only torch. The strategies
(:mod:`sheafpolicy.testing.strategies`) need ``hypothesis`` and import it only when used.
"""

from sheafpolicy.testing.checks import (
    check_cohomology,
    check_diffusion,
    check_permutation_equivariance,
    check_sheaf_laplacian,
    dense_coboundary,
    permute_sheaf,
)

_STRATEGIES = ("agent_graphs", "sheaves", "cochains", "stalk_dims")

__all__ = [
    "check_cohomology",
    "check_diffusion",
    "check_permutation_equivariance",
    "check_sheaf_laplacian",
    "dense_coboundary",
    "permute_sheaf",
    *_STRATEGIES,
]


def __getattr__(name: str):
    if name in _STRATEGIES:
        from sheafpolicy.testing import strategies

        return getattr(strategies, name)
    raise AttributeError(f"module 'sheafpolicy.testing' has no attribute {name!r}")

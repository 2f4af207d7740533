"""Property testing of sheaf operators for users: reusable checks and hypothesis strategies.

The checks (:mod:`sheafpolicy.testing.checks`) compare a :class:`~sheafpolicy.CellularSheaf`
(or, with :func:`check_operator`, an operator function of your own) with a dense reference
built from its restriction maps and need only torch; :func:`permute_sheaf` relabels a sheaf's
nodes (what :func:`check_permutation_equivariance` compares against). The strategies
(:mod:`sheafpolicy.testing.strategies`) need ``hypothesis`` and import it only when used; the
checks do dense eigensolves, slower than hypothesis's 200 ms default deadline, so give the
tests ``@settings(deadline=None)`` (see the example in ``docs/sheaves.md``).
"""

from sheafpolicy.testing.checks import (
    check_cohomology,
    check_diffusion,
    check_operator,
    check_permutation_equivariance,
    check_sheaf_laplacian,
    dense_coboundary,
    dense_normalized_laplacian,
    permute_sheaf,
)

_STRATEGIES = ("agent_graphs", "sheaves", "cochains", "stalk_dims")

__all__ = [
    "check_cohomology",
    "check_diffusion",
    "check_operator",
    "check_permutation_equivariance",
    "check_sheaf_laplacian",
    "dense_coboundary",
    "dense_normalized_laplacian",
    "permute_sheaf",
    *_STRATEGIES,
]


def __dir__() -> list[str]:
    # the lazy strategies are listed before their first use, as any attribute would be
    return sorted(set(globals()) | set(__all__))


def __getattr__(name: str):
    if name in _STRATEGIES:
        from sheafpolicy.testing import strategies

        return getattr(strategies, name)
    raise AttributeError(f"module 'sheafpolicy.testing' has no attribute {name!r}")

"""Cellular sheaves on agent graphs: restriction maps, operators, cohomology, PyG layers."""

from sheafpolicy.sheaf.learner import SheafLearner
from sheafpolicy.sheaf.maps import MAP_KINDS, RestrictionMaps
from sheafpolicy.sheaf.sheaf import CellularSheaf

__all__ = ["CellularSheaf", "MAP_KINDS", "RestrictionMaps", "SheafDiffusionConv", "SheafLearner"]


def __getattr__(name: str):
    # torch_geometric takes seconds to import; only the MessagePassing layer needs it.
    if name == "SheafDiffusionConv":
        from sheafpolicy.sheaf.conv import SheafDiffusionConv

        return SheafDiffusionConv
    raise AttributeError(f"module 'sheafpolicy.sheaf' has no attribute {name!r}")

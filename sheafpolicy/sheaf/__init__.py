"""Cellular sheaves on agent graphs: restriction maps, operators, cohomology, PyG layers."""

from sheafpolicy.sheaf.conv import SheafDiffusionConv
from sheafpolicy.sheaf.learner import SheafLearner
from sheafpolicy.sheaf.maps import MAP_KINDS, RestrictionMaps
from sheafpolicy.sheaf.sheaf import CellularSheaf

__all__ = ["CellularSheaf", "MAP_KINDS", "RestrictionMaps", "SheafDiffusionConv", "SheafLearner"]

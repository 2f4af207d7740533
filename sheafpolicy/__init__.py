"""sheafpolicy: N-agent sheaf-consensus diffusion policies on PyTorch Geometric."""

from sheafpolicy.graph import AgentGraph
from sheafpolicy.sheaf import CellularSheaf, SheafDiffusionConv, SheafLearner

__all__ = ["AgentGraph", "CellularSheaf", "SheafDiffusionConv", "SheafLearner"]
__version__ = "0.1.0"

"""sheafpolicy: N-agent sheaf-consensus diffusion policies on PyTorch Geometric."""

from sheafpolicy.graph import AgentGraph

__all__ = ["AgentGraph"]
__version__ = "0.1.0"

"""``PolicyConfig``: everything that defines a ``LatentToMPolicy``, JSON round-trippable.

``PolicyConfig(...)`` has small defaults that train on a 2-core CPU; ``PolicyConfig.from_preset(
"paper", ...)`` uses the sizes of the authors' code (Diffusion Policy's U-Net, full-width
ResNet-18) for GPUs. Loss weights and SL parameters default to the values in NOTES.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sheafpolicy.nn.normalizer import is_image_key
from sheafpolicy.nn.schedulers import SCHEDULER_KINDS
from sheafpolicy.sheaf.maps import MAP_KINDS

__all__ = ["PolicyConfig", "METHODS", "CONSENSUS_METHODS", "MESSAGE_METHODS", "HEADS", "PRESETS"]

#: ``cdp``: one centralized policy; ``nddp``: independent agents; ``ncddp``: consensus loss on the
#: whole embedding; ``ncddp_proj``: the authors' NCDDP, L_nc (weight 0.01) on a learned linear
#: projection of the embedding, the head on the unprojected one; ``latenttom``: ego/con split +
#: L_nc + L_tom + L_conf; ``latenttom_sl``: the same training, plus sheaf-Laplacian diffusion of
#: the consensus embeddings at inference.
METHODS = ("cdp", "nddp", "ncddp", "ncddp_proj", "latenttom", "latenttom_sl")
#: the methods without an ego/con split: one encoder per member gives the whole embedding
WHOLE_EMBEDDING_METHODS = ("cdp", "ncddp", "ncddp_proj")
#: the methods trained with the consensus loss L_nc (and so with a sheaf)
CONSENSUS_METHODS = ("ncddp", "ncddp_proj", "latenttom", "latenttom_sl")
#: the methods with ToM predictors and a confidence predictor
TOM_METHODS = ("latenttom", "latenttom_sl")
#: the methods whose agents exchange messages at inference (sheaf-Laplacian consensus); the others
#: act on their own observations alone, so message faults cannot touch them
MESSAGE_METHODS = ("latenttom_sl",)
#: learnable maps that L_nc can shrink to zero (docs/method.md, departure 6): refused for CONSENSUS_METHODS
SHRINKABLE_MAPS = ("diagonal", "general")
TOM_PREDICTORS = ("per_edge", "shared")
#: ``unet``: Diffusion Policy's ConditionalUnet1D; ``mlp``: ConditionalResidualMLP (cheaper, low-dim tasks)
HEADS = ("unet", "mlp")

#: Named size presets; ``"small"`` equals the dataclass defaults.
PRESETS: dict[str, dict[str, Any]] = {
    "small": {},
    "paper": dict(
        ego_dim=128, con_dim=128, encoder_hidden=(512,), image_width=64, image_features=64, num_keypoints=32,
        down_dims=(512, 1024, 2048), kernel_size=5, n_groups=8, diffusion_step_embed_dim=128,
        tom_hidden=(256,), confidence_hidden=128,
    ),
}


@dataclass
class PolicyConfig:
    """See the field comments; dims given as an int apply to every agent, a dict gives one per agent name."""

    method: str
    agents: list[str]
    edges: list[list[int]]  # undirected pairs of agent indices
    obs_shapes: dict[str, dict[str, tuple[int, ...]]]  # {agent: {"ego/..." | "con/...": shape}}; images (H, W, 3)
    action_dims: dict[str, int]
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    # embeddings and encoders
    ego_dim: int | dict[str, int] = 32
    con_dim: int | dict[str, int] = 32  # the sheaf's node stalks
    edge_dim: int | None = None  # edge stalks; None -> min of the two node stalks
    restriction_maps: str = "identity"
    encoder_hidden: tuple[int, ...] = (128,)
    image_width: int = 16  # ResNet-18 base width (64 is the standard network)
    image_features: int = 32
    num_keypoints: int = 16
    crop_fraction: float = 0.875  # 84 of 96 pixels, as in Diffusion Policy
    # The head is FiLM-conditioned on [h_ego, h_con], and with raw_lowdim_to_head also on the
    # normalised low-dim observations themselves (all of the member's low-dim keys, n_obs_steps
    # frames flattened), Diffusion Policy's conditioning, so the embedding is no bottleneck.
    raw_lowdim_to_head: bool = False
    # diffusion head
    head: str = "unet"  # one of HEADS
    down_dims: tuple[int, ...] = (32, 64, 128)  # unet
    kernel_size: int = 5  # unet
    n_groups: int = 8  # unet
    mlp_width: int = 256  # mlp: hidden width
    mlp_blocks: int = 3  # mlp: residual FiLM blocks
    diffusion_step_embed_dim: int = 64
    # cdp only: widen the head (down_dims, or mlp_width) until the parameter count matches NDDP's
    # total for the same config (every agent's encoders and head), within a few percent
    cdp_match_nddp: bool = False
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    sampler: str = "ddim"
    clip_sample: bool = True
    # auxiliary modules and losses
    tom_predictor: str = "per_edge"  # one psi per direction (paper) or one shared psi conditioned on agent ids
    tom_hidden: tuple[int, ...] = (64,)
    confidence_hidden: int = 32
    nc_weight: float | None = None  # alpha; None: 1.0, or the authors' 0.01 for ncddp_proj
    nc_projection_dim: int | None = None  # ncddp_proj: output dim of the projection (None: the embedding's)
    tom_weight: float = 0.5
    conf_weight: float = 0.5
    entropy_weight: float = 0.01  # lambda_ent
    # sheaf-Laplacian consensus at inference (latenttom_sl)
    sl_eta: float | str = 0.1  # the paper's step; "auto": the sheaf's stable_eta() (~1/lambda_max), for any graph
    sl_steps: int = 3
    sl_confidence_weighted: bool = False
    # run the N agents' networks as one vmapped call (False: a Python loop, the reference)
    batched_agents: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; expected one of {METHODS}")
        if self.nc_weight is None:
            self.nc_weight = 0.01 if self.method == "ncddp_proj" else 1.0
        self.agents = [str(a) for a in self.agents]
        if not self.agents or len(set(self.agents)) != len(self.agents):
            raise ValueError(f"agents must be distinct names, got {self.agents}")
        n = len(self.agents)
        self.edges = [[int(u), int(v)] for u, v in self.edges]
        for u, v in self.edges:
            if not (0 <= u < n and 0 <= v < n) or u == v:
                raise ValueError(f"edge {[u, v]} is not a pair of distinct agent indices in [0, {n})")
        for what in ("obs_shapes", "action_dims"):
            given = getattr(self, what)
            if set(given) != set(self.agents):
                raise ValueError(f"{what} must have one entry per agent {self.agents}, got {sorted(given)}")
        self.obs_shapes = {a: {k: tuple(int(s) for s in shape) for k, shape in self.obs_shapes[a].items()} for a in self.agents}
        for a, shapes in self.obs_shapes.items():
            for k, shape in shapes.items():
                if not (k.startswith("ego/") or k.startswith("con/")):
                    raise ValueError(f"observation key {a}/{k} must start with 'ego/' or 'con/'")
                if is_image_key(k) and (len(shape) != 3 or 3 not in (shape[0], shape[-1])):
                    raise ValueError(f"image {a}/{k} must have shape (H, W, 3) or (3, H, W), got {shape}")
                if not is_image_key(k) and len(shape) != 1:
                    raise ValueError(f"low-dim observation {a}/{k} must have shape (D,), got {shape}")
            if self.method not in WHOLE_EMBEDDING_METHODS:
                for part in ("ego/", "con/"):
                    if not any(k.startswith(part) for k in shapes):
                        raise ValueError(f"method {self.method!r} needs a {part!r} observation for agent {a}")
        self.action_dims = {a: int(self.action_dims[a]) for a in self.agents}
        for what in ("ego_dim", "con_dim"):
            value = getattr(self, what)
            if isinstance(value, Mapping):
                if set(value) != set(self.agents):
                    raise ValueError(f"{what} as a dict needs one entry per agent {self.agents}")
                setattr(self, what, {a: int(value[a]) for a in self.agents})
        for what in ("encoder_hidden", "down_dims", "tom_hidden"):
            setattr(self, what, tuple(int(d) for d in getattr(self, what)))
        _check_ranges(self)
        if self.restriction_maps not in MAP_KINDS:
            raise ValueError(f"restriction_maps must be one of {MAP_KINDS}, got {self.restriction_maps!r}")
        if self.method in CONSENSUS_METHODS and self.restriction_maps in SHRINKABLE_MAPS:
            raise ValueError(
                f"restriction_maps={self.restriction_maps!r} can shrink to zero and so zero L_nc without any agreement; "
                f"method {self.method!r} trains L_nc, so use 'identity' or 'orthogonal' (docs/method.md, departure 6)"
            )
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if self.nc_projection_dim is not None and (self.method != "ncddp_proj" or self.nc_projection_dim < 1):
            raise ValueError(f"nc_projection_dim must be None or >= 1, and only method 'ncddp_proj' has one; got "
                             f"{self.nc_projection_dim} for {self.method!r}")
        if self.cdp_match_nddp and self.method != "cdp":
            raise ValueError(f"cdp_match_nddp is an option of method 'cdp', not {self.method!r}")
        if self.tom_predictor not in TOM_PREDICTORS:
            raise ValueError(f"tom_predictor must be one of {TOM_PREDICTORS}, got {self.tom_predictor!r}")
        if self.sampler not in SCHEDULER_KINDS:
            raise ValueError(f"sampler must be one of {SCHEDULER_KINDS}, got {self.sampler!r}")
        if self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError("n_obs_steps and n_action_steps must be >= 1")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps} exceeds horizon {self.horizon}"
            )
        if self.head == "unet" and self.horizon % 2 ** (len(self.down_dims) - 1):
            raise ValueError(f"horizon {self.horizon} must be divisible by 2^(len(down_dims)-1) = {2 ** (len(self.down_dims) - 1)}")
        if not 0 < self.crop_fraction <= 1:
            raise ValueError(f"crop_fraction must be in (0, 1], got {self.crop_fraction}")
        if self.sl_steps < 0:
            raise ValueError(f"need sl_steps >= 0, got {self.sl_steps}")
        if self.num_inference_steps < 1 or self.num_inference_steps > self.num_train_timesteps:
            raise ValueError("num_inference_steps must be in [1, num_train_timesteps]")

    # ------------------------------------------------------------------ helpers
    @property
    def num_agents(self) -> int:
        return len(self.agents)

    def dim_of(self, what: str, agent: str) -> int:
        """``ego_dim`` or ``con_dim`` of ``agent``."""
        value = getattr(self, what)
        return value[agent] if isinstance(value, dict) else int(value)

    # ----------------------------------------------------------- (de)serialise
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PolicyConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"PolicyConfig: unknown fields {unknown}")
        return cls(**dict(data))

    @classmethod
    def from_preset(cls, name: str, **fields: Any) -> "PolicyConfig":
        """``PRESETS[name]`` overridden by ``fields`` (which must include the task fields)."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **fields})


# ---------------------------------------------------------------- numeric ranges (issue 11)

#: sizes that must be positive ints
_POSITIVE_INTS = ("horizon", "n_obs_steps", "n_action_steps", "image_width", "image_features", "num_keypoints",
                  "kernel_size", "n_groups", "diffusion_step_embed_dim", "num_train_timesteps", "confidence_hidden",
                  "mlp_width", "mlp_blocks")
#: loss weights: finite and >= 0
_WEIGHTS = ("nc_weight", "tom_weight", "conf_weight", "entropy_weight")


def _check_ranges(cfg: PolicyConfig) -> None:
    """Every size a positive int, every weight finite and >= 0, ``sl_eta`` positive and finite or "auto":
    a ``ValueError`` naming the field instead of a torch error (or NaN weights) later."""
    def positive(name: str, value: Any) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"PolicyConfig: {name} must be a positive int, got {value!r}")

    for name in _POSITIVE_INTS:
        positive(name, getattr(cfg, name))
    if cfg.kernel_size % 2 == 0:
        raise ValueError(f"PolicyConfig: kernel_size must be odd (the U-Net keeps the length), got {cfg.kernel_size}")
    for name in ("ego_dim", "con_dim"):
        value = getattr(cfg, name)
        for agent, d in (value.items() if isinstance(value, dict) else [("", value)]):
            positive(f"{name}[{agent}]" if agent else name, d)
    if cfg.edge_dim is not None:
        positive("edge_dim", cfg.edge_dim)
    for agent, d in cfg.action_dims.items():
        positive(f"action_dims[{agent}]", d)
    for name in ("encoder_hidden", "down_dims", "tom_hidden"):
        for i, d in enumerate(getattr(cfg, name)):
            positive(f"{name}[{i}]", d)
    if not cfg.down_dims:
        raise ValueError("PolicyConfig: down_dims needs at least one level")
    bad = [d for d in cfg.down_dims if d % cfg.n_groups]
    if bad:
        raise ValueError(f"PolicyConfig: every down_dims entry must be divisible by n_groups={cfg.n_groups}; got {bad}")
    for name in _WEIGHTS:
        value = getattr(cfg, name)
        if not (value >= 0 and math.isfinite(value)):
            raise ValueError(f"PolicyConfig: {name} must be a finite number >= 0, got {value}")
    if cfg.sl_eta != "auto" and (isinstance(cfg.sl_eta, (str, bool)) or not (cfg.sl_eta > 0 and math.isfinite(cfg.sl_eta))):
        raise ValueError(f"PolicyConfig: sl_eta must be a positive finite number or 'auto', got {cfg.sl_eta!r}")
    if not (0 < cfg.crop_fraction <= 1):
        raise ValueError(f"PolicyConfig: crop_fraction must be in (0, 1], got {cfg.crop_fraction}")

"""Run configuration: a dataclass loaded from YAML / TOML / JSON, overridden by ``key=value``.

Every value is checked against the dataclass field's type: an unknown key or a value of the
wrong type raises ``ValueError`` / ``TypeError`` naming the key. YAML is read by
:func:`load_yaml`: a duplicate key is an error (not "the last one wins"), and ``1e-4`` is a float
as in YAML 1.2 (PyYAML's YAML 1.1 would read it as a string). Strings from the command line
are parsed for the target type (``steps=200`` -> ``int``, ``betas=0.9,0.999`` -> tuple,
``grad_clip=none`` -> ``None``); values from files must already have the right type (an
``int`` is accepted where a ``float`` is expected, nothing else is converted).

The ``policy`` section is a mapping of overrides for the policy layer's ``PolicyConfig``; it is
checked against that dataclass with :func:`check_mapping` by whoever builds the policy.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml

from sheafpolicy.policy.config import METHODS, PolicyConfig
from sheafpolicy.train.device import check_device_name

__all__ = [
    "RECORD_KEEPING_KEYS",
    "TrainConfig",
    "check_mapping",
    "load_config",
    "load_yaml",
    "parse_overrides",
    "read_config_file",
    "save_config",
]


#: config keys that change how a run is logged, saved, shown or where it computes, not the experiment:
#: runs that differ only in these are the same experiment (their results may be pooled)
RECORD_KEEPING_KEYS = frozenset({"log_every", "checkpoint_every", "keep_checkpoints", "keep_every", "progress",
                                 "torch_threads", "device"})


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses duplicate keys and reads YAML 1.2 floats (``1e-4``, ``2E+3``)."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    loader.flatten_mapping(node)  # resolve ``<<`` merge keys first; an explicit key may override them
    seen: dict[Any, Any] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            line = key_node.start_mark.line + 1
            raise yaml.constructor.ConstructorError(None, None, f"the key {key!r} appears twice (again on line {line})")
        seen[key] = True
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
# YAML 1.1 needs a dot in a float; 1.2 (and every user) also writes 1e-4 and 2E+3
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def load_yaml(text: str) -> Any:
    """Parse YAML text: safe types only, duplicate keys refused, ``1e-4`` read as a float."""
    return yaml.load(text, Loader=_StrictLoader)


def _refuse_duplicate_json_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [k for k, _ in pairs]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        raise ValueError(f"the key {repeated[0]!r} appears twice")
    return dict(pairs)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs besides the dataset's contents; saved as ``config.json``."""

    task: str = "pusht2"
    method: str = "latenttom"
    data: str = ""
    seed: int = 0
    steps: int = 2000
    batch_size: int = 32
    # AdamW and the cosine schedule with linear warm-up (Diffusion Policy's defaults).
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    # Global gradient-norm clipping; None turns it off.
    grad_clip: float | None = 1.0
    # EMA of the weights (power 0.75, max decay 0.9999 as in Diffusion Policy); evaluation uses it.
    ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    log_every: int = 10
    checkpoint_every: int = 500
    # Periodic evaluation rollouts (``sheafpolicy train``): every ``eval_every`` steps and at the
    # end, ``eval_episodes`` seeded episodes of the EMA policy into ``eval_metrics.csv``; 0 = never.
    eval_every: int = 0
    eval_episodes: int = 5
    keep_checkpoints: int = 2
    # Checkpoints at multiples of ``keep_every`` steps are kept beside the newest ``keep_checkpoints``
    # (a learning curve evaluates them afterwards); 0 = none.
    keep_every: int = 0
    # Diffusion Policy's sampler lets a window run at most n_action_steps - 1 steps past an
    # episode's end, so an episode's last horizon - n_obs_steps - n_action_steps + 1 steps (the
    # final approach, where short episodes decide success) are never a window's current
    # observation; true lets windows run on to the end, actions past it padded (docs/training.md).
    windows_to_episode_end: bool = False
    # DataLoader worker processes for image datasets (low-dim ones sit on the device and need none);
    # None: 0 on the CPU (the workers would take the training's cores), min(4, cores - 1) on a GPU.
    num_workers: int | None = None
    torch_threads: int = 1
    progress: bool = True
    # Where and how the run computes (docs/training.md, "Devices and precision"): auto, cpu, cuda,
    # cuda:K or mps; auto is CUDA when present (cuda:<LOCAL_RANK> under torchrun), else the CPU.
    # config.json records the device the run used. bf16 / fp16: autocast (fp16 with a GradScaler).
    # compile: torch.compile of the per-agent stacks (encoders, U-Nets, predictors).
    device: str = "auto"
    precision: Literal["fp32", "bf16", "fp16"] = "fp32"
    compile: bool = False
    # The policy network: a PolicyConfig preset ("small" trains on a 2-core CPU, "paper" is the
    # authors' size) and overrides of its fields (checked against PolicyConfig).
    policy_preset: str = "small"
    # The agent graph the policy's sheaf lives on: a :func:`~sheafpolicy.graph.parse_graph` spec
    # (complete, ring, chain, star, grid:RxC, a JSON edge list or an edge-list file) over the
    # dataset's agents; none = the dataset's own graph. The run's config.json records the graph
    # used, canonical (a name, or the edge list itself).
    graph: str | None = None
    policy: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"config: method must be one of {', '.join(METHODS)}; got {self.method!r}")
        for name in ("steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints", "torch_threads", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"config: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "seed", "eval_every", "keep_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"config: {name} must be >= 0, got {getattr(self, name)}")
        if self.num_workers is not None and self.num_workers < 0:
            raise ValueError(f"config: num_workers must be >= 0 or none (automatic), got {self.num_workers}")
        check_device_name(self.device, where="config: device")
        # every float finite and in range (a NaN fails every comparison, so each test is written to pass only in range)
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"config: lr must be a positive finite number, got {self.lr}")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"config: betas must lie in [0, 1), got {self.betas}")
        if not (self.weight_decay >= 0 and math.isfinite(self.weight_decay)):
            raise ValueError(f"config: weight_decay must be a finite number >= 0, got {self.weight_decay}")
        if self.grad_clip is not None and not (self.grad_clip > 0 and math.isfinite(self.grad_clip)):
            raise ValueError(f"config: grad_clip must be a positive finite number or none, got {self.grad_clip}")
        if not (self.ema_power > 0 and math.isfinite(self.ema_power)):
            raise ValueError(f"config: ema_power must be a positive finite number (turn averaging off with ema=false), "
                             f"got {self.ema_power}")
        if not 0.0 < self.ema_max_decay < 1.0:
            raise ValueError(f"config: ema_max_decay must lie in (0, 1), got {self.ema_max_decay}")

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        return cls(**check_mapping(cls, data, where="config"))

    def replace(self, **changes: Any) -> "TrainConfig":
        return TrainConfig.from_dict({**self.to_dict(), **changes})


def _to_plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    return value


# --------------------------------------------------------------------------- type checking


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _parse_text(text: str, tp: Any, key: str) -> Any:
    """Parse a command-line string for the type ``tp``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.strip().lower() in ("none", "null", "~"):
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _parse_text(text, arg, key)
            except (TypeError, ValueError):
                continue
        raise TypeError(f"{key}: cannot read {text!r} as {_type_name(tp)}")
    if tp is bool:
        lowered = text.strip().lower()
        if lowered in ("true", "yes", "on", "1"):
            return True
        if lowered in ("false", "no", "off", "0"):
            return False
        raise TypeError(f"{key}: expected a bool (true/false), got {text!r}")
    if tp is int:
        try:
            return int(text)
        except ValueError:
            raise TypeError(f"{key}: expected an int, got {text!r}") from None
    if tp is float:
        try:
            return float(text)
        except ValueError:
            raise TypeError(f"{key}: expected a float, got {text!r}") from None
    if tp is str or tp is Any:
        return text if tp is str else load_yaml(text)
    if origin is Literal:
        return text
    if origin in (tuple, list):
        stripped = text.strip()
        if stripped.startswith("["):
            items = load_yaml(stripped)
            return _check_value(items, tp, key)
        parts = [p.strip() for p in stripped.split(",") if p.strip()]
        inner = args[0] if args else Any
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(parts) != len(args):
                raise TypeError(f"{key}: expected {len(args)} comma-separated values, got {text!r}")
            return tuple(_parse_text(p, a, key) for p, a in zip(parts, args))
        return origin(_parse_text(p, inner, key) for p in parts)
    if origin is dict or tp is dict:
        try:
            value = load_yaml(text)
        except yaml.YAMLError:
            value = None
        if not isinstance(value, dict):
            raise TypeError(f"{key}: expected a mapping such as {{a: 1}}, got {text!r}")
        return value
    raise TypeError(f"{key}: no command-line parser for type {_type_name(tp)}")


def _check_value(value: Any, tp: Any, key: str) -> Any:
    """Check (and normalise: list -> tuple, int -> float) a value read from a file."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _check_value(value, arg, key)
            except TypeError:
                continue
        raise TypeError(f"{key}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{key}: must be one of {', '.join(map(str, args))}; got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise TypeError(f"{key}: expected a bool, got {type(value).__name__} {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{key}: expected an int, got {type(value).__name__} {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"{key}: expected a float, got {type(value).__name__} {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise TypeError(f"{key}: expected a string, got {type(value).__name__} {value!r}")
        return value
    if origin in (tuple, list) or tp in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{key}: expected a list, got {type(value).__name__} {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise TypeError(f"{key}: expected {len(args)} values, got {len(value)}")
            return tuple(_check_value(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        items = [_check_value(v, inner, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if (origin or tp) is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise TypeError(f"{key}: expected a mapping, got {type(value).__name__} {value!r}")
        value_type = args[1] if len(args) == 2 else Any
        return {k: _check_value(v, value_type, f"{key}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise TypeError(f"{key}: expected a mapping for {tp.__name__}, got {value!r}")
        return tp(**check_mapping(tp, value, where=key))
    if isinstance(tp, type):
        if not isinstance(value, tp):
            raise TypeError(f"{key}: expected {tp.__name__}, got {type(value).__name__} {value!r}")
        return value
    return value


def check_mapping(cls: type, mapping: dict[str, Any], *, where: str = "config", from_text: bool = False) -> dict[str, Any]:
    """Check ``mapping`` against the fields of dataclass ``cls``; return the checked values.

    ``from_text=True`` parses string values (command-line overrides) for the field's type.
    Raises ``ValueError`` for an unknown key, ``TypeError`` for a value of the wrong type.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    checked = {}
    for key, value in mapping.items():
        if key not in fields:
            raise ValueError(
                f"{where}: unknown key {key!r} for {cls.__name__}; known keys: {', '.join(sorted(fields))}"
            )
        name = f"{where}.{key}"
        tp = hints[key]
        if from_text and isinstance(value, str):
            value = _parse_text(value, tp, name)
        checked[key] = _check_value(value, tp, name)
    return checked


# --------------------------------------------------------------------------- files and overrides


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a YAML / TOML / JSON config file (not yet checked)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    suffix = path.suffix.lower()
    parsers = {".yaml": load_yaml, ".yml": load_yaml, ".toml": tomllib.loads,
               ".json": lambda text: json.loads(text, object_pairs_hook=_refuse_duplicate_json_keys)}
    if suffix not in parsers:
        raise ValueError(f"config file {path}: unknown format {suffix!r} (use .yaml, .yml, .toml or .json)")
    try:
        data = parsers[suffix](path.read_text())
    except (yaml.YAMLError, ValueError) as exc:  # TOMLDecodeError and JSONDecodeError are ValueErrors
        raise ValueError(f"config file {path}: cannot parse: {' '.join(str(exc).split())}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"config file {path}: the top level must be a mapping, got {type(data).__name__}")
    return data


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["steps=10", "policy.horizon=16"]`` -> ``{"steps": "10", "policy": {"horizon": "16"}}``."""
    result: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"override {item!r} is not of the form key=value")
        parts = key.split(".")
        node = result
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {item!r} conflicts with an earlier override of {part!r}")
        node[parts[-1]] = value
    return result


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def load_config(
    path: str | Path | None = None,
    overrides: list[str] | None = None,
    base: dict[str, Any] | None = None,
    policy_config_cls: type | None = None,
) -> TrainConfig:
    """Defaults <- ``base`` <- the file at ``path`` <- ``key=value`` overrides.

    The ``policy`` section is checked against ``policy_config_cls`` (default: the policy
    layer's ``PolicyConfig``).
    """
    policy_config_cls = policy_config_cls or PolicyConfig
    data = dict(base or {})
    if path is not None:
        data = _merge(data, read_config_file(path))
    data = check_mapping(TrainConfig, data, where="config")
    text = parse_overrides(overrides or [])
    policy_text = text.pop("policy", {})
    if not isinstance(policy_text, dict):
        raise ValueError(f"override policy={policy_text}: policy is a section; set its fields as policy.<field>=value")
    data = _merge(data, check_mapping(TrainConfig, text, where="override", from_text=True))
    policy = check_mapping(policy_config_cls, dict(data.get("policy", {})), where="config.policy")
    policy.update(check_mapping(policy_config_cls, policy_text, where="override policy", from_text=True))
    data["policy"] = policy
    return TrainConfig(**data)


def save_config(config: TrainConfig, path: str | Path) -> None:
    """Write the config as JSON (temp file + ``os.replace``)."""
    from sheafpolicy.train.checkpoint import atomic_write_text

    atomic_write_text(Path(path), json.dumps(config.to_dict(), indent=2, sort_keys=True) + "\n")

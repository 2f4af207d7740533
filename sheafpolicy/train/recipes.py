"""Named training recipes: how many demonstrations, which task options, how many steps and which
:class:`~sheafpolicy.train.config.TrainConfig` overrides a comparison uses.

``reproduce`` and ``sweep`` train a task with :func:`protocol_recipe` unless told otherwise,
``demo`` with :data:`DEMO_RECIPE`, and ``benchmarks/learning_curve.py`` measures any of them (docs/training.md
says what each bought, with numbers).
"""

from __future__ import annotations

import dataclasses
from typing import Any

__all__ = ["DEMO_RECIPE", "RECIPES", "Recipe", "fill_budget", "get_recipe", "protocol_recipe"]


@dataclasses.dataclass(frozen=True)
class Recipe:
    """``demos`` expert episodes (collection seeds 0..) collected with task options ``env`` (they
    also hold at evaluation, e.g. ``action_mode``) and ``action_noise`` (``sheafpolicy collect
    --action-noise``: the expert acts perturbed, its clean actions are stored), ``steps`` training
    steps, ``train``: TrainConfig overrides, the ``policy`` section included. ``eval_env``: task
    options that evaluation sets back (demonstrations from a wider start distribution than the
    task's, e.g. ``goal_yaw_spread_deg``, are evaluated on the task's own)."""

    demos: int
    steps: int
    train: dict[str, Any]
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    action_noise: float = 0.0
    eval_env: dict[str, Any] = dataclasses.field(default_factory=dict)


_MLP_H16 = {"head": "mlp", "horizon": 16, "n_action_steps": 8, "mlp_width": 256, "mlp_blocks": 3}
_ABSOLUTE = {"action_mode": "absolute"}
# twice mlp_h16_abs's demonstrations and three times its steps (it had not flattened at 8000),
# re-planning every 2 control steps (training does not depend on it; CDP 56% -> 76% at 24000 steps)
_LONG = Recipe(600, 24000, {"batch_size": 64, "lr": 1e-3, "warmup_steps": 500,
                            "policy": {**_MLP_H16, "n_action_steps": 2}}, env=_ABSOLUTE)


def _long_with(**policy: Any) -> Recipe:
    """``_LONG`` with ``policy`` fields changed."""
    return dataclasses.replace(_LONG, train={**_LONG.train, "policy": {**_LONG.train["policy"], **policy}})


# _LONG with training windows that run to each episode's end: with Diffusion Policy's sampler the
# last 13 steps of every episode (horizon 16, 2 observation frames, 2 executed actions) are never a
# current observation
_TO_END = dataclasses.replace(_LONG, train={**_LONG.train, "windows_to_episode_end": True})

# _TO_END with Diffusion Policy's own head, its 1-D U-Net at the old demo's [32, 64], in place of
# the residual MLP, at half the steps (a U-Net step costs about 4x an MLP step here)
_UNET_TO_END = dataclasses.replace(_TO_END, steps=12000, train={**_TO_END.train, "policy": {
    "head": "unet", "horizon": 16, "n_action_steps": 2, "down_dims": [32, 64]}})

_UNET_YAWSPREAD = dataclasses.replace(_UNET_TO_END, steps=16000, env={**_ABSOLUTE, "goal_yaw_spread_deg": 8.0},
                                      eval_env={"goal_yaw_spread_deg": 0.0})

RECIPES: dict[str, Recipe] = {
    # the old demo's network and lr, as in issue 10's check (two [32, 64] U-Nets, horizon 8)
    "unet_h8": Recipe(120, 6000, {"batch_size": 32, "lr": 1e-3, "warmup_steps": 50,
                                  "policy": {"horizon": 8, "n_action_steps": 4, "down_dims": [32, 64]}}),
    # the residual-MLP head (matmuls only), Diffusion Policy's Push-T window, more demonstrations
    "mlp_h16": Recipe(300, 8000, {"batch_size": 64, "lr": 1e-3, "warmup_steps": 200, "policy": dict(_MLP_H16)}),
    # the same with absolute actions (commanded positions) instead of displacements
    "mlp_h16_abs": Recipe(300, 8000, {"batch_size": 64, "lr": 1e-3, "warmup_steps": 200, "policy": dict(_MLP_H16)},
                          env=_ABSOLUTE),
    "mlp_h16_abs_long": _LONG,
    # _LONG on demonstrations collected with the expert acting perturbed (DART): the stored clean
    # actions show how it recovers from the states a policy drifts into (measured worse)
    "mlp_h16_abs_dart": dataclasses.replace(_LONG, action_noise=0.5),
    # _LONG with the heads FiLM-conditioned on the raw low-dim observations too (finding 2; worse)
    "mlp_h16_abs_long_raw": _long_with(raw_lowdim_to_head=True),
    # _LONG on twice the demonstrations (no better)
    "mlp_h16_abs_long_1200": dataclasses.replace(_LONG, demos=1200),
    # _LONG with each command given as its offset from the measured tip (action_mode="relative"):
    # for pusht2's compliant tips the action is the spring's stretch, so the push force itself
    "mlp_h16_rel_long": dataclasses.replace(_LONG, env={"action_mode": "relative"}),
    # _LONG without pusht2's spring stretch in ego/eef (force_sensing=False): the stretch is the last
    # command minus the tip, from which a policy can copy its previous action
    "mlp_h16_abs_long_nostretch": dataclasses.replace(_LONG, env={**_ABSOLUTE, "force_sensing": False}),
    # _LONG conditioned on the current observation only (n_obs_steps=1): two frames show the tips'
    # velocity, from which a policy can extrapolate its next command instead of reading the task
    "mlp_h16_abs_long_obs1": _long_with(n_obs_steps=1),
    "mlp_h16_abs_long_to_end": _TO_END,
    # _LONG on pusht2 demonstrations whose goal is turned up to 8 deg from the T's start: the expert's
    # orientation feedback then shows how to correct a yaw error, which on the task's own starts it
    # keeps within about 1 deg; evaluated on the task's starts (goal yaw = initial yaw)
    "mlp_h16_abs_long_yawspread": dataclasses.replace(_LONG, env={**_ABSOLUTE, "goal_yaw_spread_deg": 8.0},
                                                      eval_env={"goal_yaw_spread_deg": 0.0}),
    # _TO_END on twice and four times the demonstrations
    "mlp_h16_abs_long_to_end_1200": dataclasses.replace(_TO_END, demos=1200),
    "mlp_h16_abs_long_to_end_2400": dataclasses.replace(_TO_END, demos=2400),
    "unet_h16_abs_to_end": _UNET_TO_END,
    # the same trained to 20000 steps (17.8-19.7 CPU minutes measured; at 12000 it was still rising)
    "unet_h16_abs_to_end_20k": dataclasses.replace(_UNET_TO_END, steps=20000),
    # the U-Net half as wide again, [48, 96], at the steps that fit the same CPU time (a step costs
    # about 1.5x: 71 ms against 48 ms at batch 64, one thread)
    "unet_wide_h16_abs_to_end": dataclasses.replace(_UNET_TO_END, steps=13000, train={**_UNET_TO_END.train, "policy": {
        **_UNET_TO_END.train["policy"], "down_dims": [48, 96]}}),
    # _UNET_TO_END on mlp_h16_abs_long_yawspread's demonstrations (the goal turned up to 8 deg from
    # the T's start), evaluated on the task's own starts, at 16000 steps (at 20000 a run took 23.7
    # CPU minutes with another training beside it, over the 20-minute budget)
    "unet_h16_abs_yawspread": _UNET_YAWSPREAD,
    "unet_h16_abs_yawspread_20k": dataclasses.replace(_UNET_YAWSPREAD, steps=20000),
    # the same with the goal turned up to 12 deg (the expert: 40/40 at 12 and 14 deg): the U-Net's
    # failures end turned 7-13 deg, beyond the 8 deg corrections the demonstrations above show
    "unet_h16_abs_yawspread12": dataclasses.replace(_UNET_YAWSPREAD, env={**_ABSOLUTE, "goal_yaw_spread_deg": 12.0}),
    # _TO_END trained half as long again (transport_n had not flattened at 24000 steps)
    "mlp_h16_abs_to_end_36k": dataclasses.replace(_TO_END, steps=36000),
    # mlp_h16_abs with pusht2's T shown relative to its goal pose (object_view="goal")
    "mlp_h16_abs_goal": Recipe(300, 8000, {"batch_size": 64, "lr": 1e-3, "warmup_steps": 200,
                                           "policy": dict(_MLP_H16)}, env={**_ABSOLUTE, "object_view": "goal"}),
    # the demo's: _LONG on a budget that fits make demo (< 10 minutes on 2 cores)
    "mlp_h16_abs_demo": dataclasses.replace(_LONG, demos=300, steps=4000,
                                            train={**_LONG.train, "warmup_steps": 200}),
}
# the protocol's recipe of every task without its own: since 2026-12-17 (mlp_h16_abs_long before),
# the same with windows that reach each episode's end (transport_n's CDP 0/50 -> 28/50 at 24000
# steps; docs/training.md)
_PROTOCOL_RECIPE = "mlp_h16_abs_long_to_end"
# tasks with their own: pusht2 since 2026-12-18, the one recipe whose CDP reaches 90% there
# (142/150 [90, 97] over three seeds, against 70/100 for _PROTOCOL_RECIPE); its demonstrations
# turn the goal, a pusht2 option that another task refuses
_TASK_PROTOCOL_RECIPES = {"pusht2": "unet_h16_abs_yawspread12"}
DEMO_RECIPE = "mlp_h16_abs_demo"


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name``; an unknown name is a ValueError listing the known ones."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; recipes are {', '.join(sorted(RECIPES))}")
    return RECIPES[name]


def protocol_recipe(task: str) -> str:
    """The name of the recipe the protocol trains ``task`` with: the task's own where it has one,
    else the recipe every other task shares."""
    return _TASK_PROTOCOL_RECIPES.get(task, _PROTOCOL_RECIPE)


def fill_budget(args: Any) -> Recipe:
    """``args.recipe``'s recipe (:func:`protocol_recipe` of ``args.task`` where ``None``), with
    ``args.steps`` and ``args.collect_episodes`` (command-line values, ``None`` when not given) set
    to the recipe's where not given."""
    args.recipe = protocol_recipe(args.task) if args.recipe is None else args.recipe
    recipe = get_recipe(args.recipe)
    args.steps = recipe.steps if args.steps is None else args.steps
    args.collect_episodes = recipe.demos if args.collect_episodes is None else args.collect_episodes
    return recipe

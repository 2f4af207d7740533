"""Devices, precision and compiled stacks on a CPU-only machine.

No GPU here: the ``meta`` device stands in for one. A tensor left on the CPU while the policy
moved to ``meta`` makes torch refuse the computation, as a GPU would. The CUDA tests at the end
run only where CUDA is (they skip cleanly otherwise).
"""

from __future__ import annotations

import json
import os

import pytest
import torch
from torch import nn
from torch.utils.data import default_collate

from test_train import AGENTS, CON, EGO, SyntheticSequences, tiny_config, tiny_policy, train_toy_run

from sheafpolicy.data.device_dataset import DeviceDataset
from sheafpolicy.graph import AgentGraph
from sheafpolicy.nn.stacking import ModuleStack
from sheafpolicy.policy import LatentToMPolicy, PolicyConfig
from sheafpolicy.sheaf.stalks import StalkLayout
from sheafpolicy.train import Trainer, load_checkpoint, latest_checkpoint, load_config
from sheafpolicy.train.build import load_policy
from sheafpolicy.train.device import autocast, compile_stacks, resolve_device, to_device
from sheafpolicy.train.metrics import read_metrics

METHODS = ("cdp", "nddp", "ncddp", "latenttom", "latenttom_sl")
#: host-side bookkeeping that stays on the CPU by design: graph structure and stalk offsets/masks
#: (indices computed on the host; the device copies of what the forward pass needs are buffers)
HOST_SIDE = (AgentGraph, StalkLayout)
#: ModuleStack's member template: structure only, always on the meta device (its tensors are the stack's)
TEMPLATE = "_template"
no_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def tensors_not_on(root: object, device: str) -> list[str]:
    """Paths of every tensor reachable from ``root`` (parameters, buffers, plain attributes such as the
    noise schedulers' tables) that is not on ``device``, outside :data:`HOST_SIDE` objects."""
    found, seen = [], set()

    def walk(obj: object, path: str) -> None:
        if id(obj) in seen or isinstance(obj, HOST_SIDE):
            return
        seen.add(id(obj))
        if isinstance(obj, torch.Tensor):
            if obj.device.type != device:
                found.append(f"{path} ({obj.device})")
        elif isinstance(obj, dict):
            for key, value in obj.items():
                walk(value, f"{path}[{key!r}]")
        elif isinstance(obj, (list, tuple)):
            for i, value in enumerate(obj):
                walk(value, f"{path}[{i}]")
        elif type(obj).__module__.split(".")[0] in ("sheafpolicy", "torch", "diffusers") and hasattr(obj, "__dict__"):
            for key, value in vars(obj).items():
                if key != TEMPLATE:
                    walk(value, f"{path}.{key}")

    walk(root, "policy")
    return found


def batch_of(n: int = 4) -> dict:
    data = SyntheticSequences()
    return default_collate([data[i] for i in range(n)])


def heterogeneous_policy() -> LatentToMPolicy:
    """Agents with different consensus stalks (the sheaf's padded layout and masks in play)."""
    config = PolicyConfig(
        method="latenttom", agents=list(AGENTS), edges=[[0, 1]],
        obs_shapes={a: {"ego/eef": (EGO,), "con/state": (CON,)} for a in AGENTS}, action_dims={a: 2 for a in AGENTS},
        horizon=4, n_obs_steps=2, n_action_steps=2, ego_dim=4, con_dim={"arm0": 4, "arm1": 6}, restriction_maps="orthogonal",
        encoder_hidden=(8,),
        down_dims=(8, 16), diffusion_step_embed_dim=8, tom_hidden=(8,), confidence_hidden=8, num_inference_steps=2,
    )
    return LatentToMPolicy(config)


# ---------------------------------------------------------------- moving the policy


@pytest.mark.parametrize("method", METHODS)
def test_to_carries_every_tensor_and_the_policy_computes_there(method):
    policy = tiny_policy(method)
    assert tensors_not_on(policy, "cpu") == []
    policy.to("meta")
    assert tensors_not_on(policy, "meta") == []  # normaliser, sheaf maps, schedulers' tables, every buffer
    assert policy.device.type == "meta"
    batch = to_device(batch_of(), torch.device("meta"))
    out = policy.compute_loss(batch)
    out["loss"].backward()
    assert out["loss"].device.type == "meta"
    assert all(p.grad.device.type == "meta" for p in policy.parameters() if p.grad is not None)
    if method != "latenttom_sl":  # SL checks its step against lambda_max(L): a number only a real device holds
        actions = policy.eval().predict_action(batch["obs"])
        assert {a: (x.device.type, tuple(x.shape)) for a, x in actions.items()} == {a: ("meta", (4, 2, 2)) for a in AGENTS}


def test_a_rollouts_host_observations_and_noise_are_moved_to_the_policys_device():
    # what an evaluation on a GPU does: the simulator's observations and each episode's noise are
    # CPU tensors, batched over the lockstep episodes; the policy takes them to its device
    policy = tiny_policy("latenttom").to("meta").eval()
    obs = batch_of(3)["obs"]
    noise = {a: torch.randn(3, policy.cfg.horizon, policy.cfg.action_dims[a]) for a in AGENTS}
    actions = policy.predict_action(obs, noise=noise)
    assert {a: (x.device.type, tuple(x.shape)) for a, x in actions.items()} == {a: ("meta", (3, 2, 2)) for a in AGENTS}


def test_agents_with_different_stalks_compute_on_the_device():
    policy = heterogeneous_policy().to("meta")
    assert tensors_not_on(policy, "meta") == []
    batch = to_device(batch_of(), torch.device("meta"))
    policy.compute_loss(batch)["loss"].backward()
    assert tensors_not_on(heterogeneous_policy().agent(1).to("meta"), "meta") == []  # the standalone agent module too


def test_a_checkpoint_loads_on_another_device(tmp_path):
    train_toy_run(tmp_path / "run", "latenttom_sl")
    policy, _ = load_policy(tmp_path / "run", device=torch.device("meta"))
    assert tensors_not_on(policy, "meta") == []
    cpu, _ = load_policy(tmp_path / "run")
    assert tensors_not_on(cpu, "cpu") == [] and not cpu.training


# ---------------------------------------------------------------- device names


def test_device_names_are_checked_in_the_config_and_on_the_machine():
    assert resolve_device("cpu") == torch.device("cpu")
    assert load_config(None, ["device=cuda:1"]).device == "cuda:1"  # a config may name another machine's device
    for bad in ("gpu", "cuda:x", "cpu:0", "CUDA"):
        with pytest.raises(ValueError, match="device must be auto, cpu, cuda, cuda:K or mps"):
            load_config(None, [f"device={bad}"])
    with pytest.raises(ValueError, match="precision.*must be one of fp32, bf16, fp16"):
        load_config(None, ["precision=fp8"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_auto_is_the_cpu_without_cuda_and_cuda_is_refused_with_the_way_out():
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"device=cuda: CUDA is not available here .*use device=cpu or device=auto"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="device=cuda"):
        Trainer(tiny_config(device="cuda"), tiny_policy(), SyntheticSequences(), "unused")


# ---------------------------------------------------------------- data on the device


def test_device_dataset_batches_are_the_dataloader_batches():
    data = SyntheticSequences()
    on_device = DeviceDataset(data, "cpu")
    indices = [5, 0, 17, 5]
    expected = default_collate([data[i] for i in indices])
    got = on_device.batch(indices)
    assert torch.equal(got["action"]["arm1"], expected["action"]["arm1"])
    assert torch.equal(got["obs"]["arm0"]["con/state"], expected["obs"]["arm0"]["con/state"])
    assert on_device.nbytes() == sum(t.numel() * 4 for t in torch.utils._pytree.tree_flatten(expected)[0]) * len(data) // 4
    assert DeviceDataset.suits(data[0])
    assert not DeviceDataset.suits({"obs": {"arm0": {"ego/wrist_rgb": torch.zeros(2, 8, 8, 3, dtype=torch.uint8)}}})


class WithImages(torch.utils.data.Dataset):
    """SyntheticSequences plus a uint8 camera image per agent (what DeviceDataset leaves to a DataLoader)."""

    def __init__(self):
        self.items = SyntheticSequences().items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int):
        item = self.items[i]
        obs = {a: {**o, "con/camera_rgb": torch.zeros(2, 8, 8, 3, dtype=torch.uint8)} for a, o in item["obs"].items()}
        return {**item, "obs": obs}


@pytest.mark.filterwarnings("ignore:'pin_memory' argument is set as true")  # the CUDA loader, built on the CPU
def test_the_trainer_stacks_low_dim_data_on_the_device_once_and_loads_images_pinned_with_workers(tmp_path, monkeypatch):
    import sheafpolicy.train.trainer as trainer_module

    loaders, stacked = [], []
    real_loader = trainer_module.DataLoader
    monkeypatch.setattr(trainer_module, "DataLoader", lambda *args, **kwargs: loaders.append(kwargs) or real_loader(*args, **kwargs))

    class Counted(DeviceDataset):
        def __init__(self, *args, **kwargs):
            stacked.append(args[1])
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(trainer_module, "DeviceDataset", Counted)
    Trainer(tiny_config(steps=4), tiny_policy(), SyntheticSequences(), tmp_path / "lowdim").fit()
    assert stacked == [torch.device("cpu")] and loaders == []  # stacked once; no DataLoader

    trainer = Trainer(tiny_config(steps=4), tiny_policy(), WithImages(), tmp_path / "images")
    trainer._batches()
    assert (loaders[-1]["num_workers"], loaders[-1]["pin_memory"]) == (0, False)  # on the CPU: its cores train
    trainer.device = torch.device("cuda")  # the loader a GPU run builds (it is not iterated here)
    trainer._batches()
    assert (loaders[-1]["num_workers"], loaders[-1]["pin_memory"]) == (min(4, max(os.cpu_count() - 1, 0)), True)
    assert len(stacked) == 1  # images are not stacked


def test_image_observations_are_cropped_on_the_device():
    from test_policy import make_batch, make_config, normalizer_data

    config = make_config("latenttom", image=True)  # arm0 sees a uint8 camera image [B, T, 12, 12, 3]
    policy = LatentToMPolicy(config)
    batch = make_batch(config)
    policy.fit_normalizer(normalizer_data(batch))
    policy.to("meta")
    assert tensors_not_on(policy, "meta") == []  # the ResNet encoder with the rest
    on_device = to_device(batch, torch.device("meta"))
    assert on_device["obs"]["arm0"]["con/camera_rgb"].dtype == torch.uint8  # bytes travel; floats are made there
    # the random crop's windows are drawn and gathered on the device (a CPU index would be refused)
    policy.compute_loss(on_device)["loss"].backward()


# ---------------------------------------------------------------- precision and compile


def test_bf16_autocast_runs_the_networks_in_bfloat16_and_keeps_fp32_weights(tmp_path):
    seen = []
    policy = tiny_policy()
    linear = next(m for m in policy.modules() if isinstance(m, nn.Linear))
    batch = batch_of()
    torch.manual_seed(0)
    fp32 = float(policy.compute_loss(batch)["loss"].detach())
    with autocast(torch.device("cpu"), "bf16"):
        out = torch.func.functional_call(linear, dict(linear.named_parameters()), (torch.randn(3, linear.in_features),))
        seen.append(out.dtype)
        torch.manual_seed(0)
        bf16 = float(policy.compute_loss(batch)["loss"].detach())
    assert seen == [torch.bfloat16]
    assert bf16 == pytest.approx(fp32, rel=0.05) and bf16 != fp32  # the same loss, to bfloat16's 3 digits
    losses = Trainer(tiny_config(precision="bf16", steps=4), tiny_policy(), SyntheticSequences(), tmp_path).fit()
    assert all(torch.isfinite(torch.tensor(losses)))
    state = load_checkpoint(latest_checkpoint(tmp_path))[0]
    assert {t.dtype for t in state["model"].values() if t.is_floating_point()} == {torch.float32}


def test_fp16_scales_the_loss_and_a_resumed_run_restores_the_scaler(tmp_path):
    config = tiny_config(precision="fp16", steps=4, checkpoint_every=2)
    torch.manual_seed(123)
    full = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path / "full").fit()
    torch.manual_seed(123)
    first = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path / "split").fit(stop_at=2)
    second = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path / "split").fit(resume=True)
    assert first + second == full
    rows = read_metrics(tmp_path / "full" / "metrics.csv")
    assert all(r["grad_scale"] > 1 for r in rows)  # GradScaler's scale (65536 at the start, halved on overflow)
    assert "grad_scaler" in load_checkpoint(latest_checkpoint(tmp_path / "full"))[1]


def test_compiled_stacks_compute_the_same_and_keep_their_state_dict_keys():
    torch.manual_seed(0)
    stack = ModuleStack([nn.Sequential(nn.Linear(3, 8), nn.Mish(), nn.Linear(8, 2)) for _ in range(2)])
    inputs = [(torch.randn(5, 3),), (torch.randn(5, 3),)]
    expected, keys = stack(inputs), list(stack.state_dict())
    holder = nn.ModuleDict({"stack": stack})
    assert compile_stacks(holder, backend="eager") == 1  # dynamo traces the vmapped stack (eager: no codegen)
    for got, want in zip(stack(inputs), expected):
        torch.testing.assert_close(got, want)
    assert list(stack.state_dict()) == keys


def test_device_and_compile_may_change_on_resume_and_the_config_records_the_device(tmp_path, monkeypatch):
    import sheafpolicy.train.trainer as trainer_module

    compiled = []
    monkeypatch.setattr(trainer_module, "compile_stacks", lambda module: compiled.append(module) or 0)
    torch.manual_seed(123)
    Trainer(tiny_config(steps=4, device="auto"), tiny_policy(), SyntheticSequences(), tmp_path).fit(stop_at=3)
    assert json.loads((tmp_path / "config.json").read_text())["device"] == "cpu" and compiled == []
    policy = tiny_policy()
    resumed = Trainer(tiny_config(steps=4, device="cpu", compile=True), policy, SyntheticSequences(), tmp_path)
    resumed.fit(resume=True)
    assert compiled == [policy] and resumed.step == 4
    with pytest.raises(ValueError, match="precision"):
        Trainer(tiny_config(steps=4, precision="bf16"), tiny_policy(), SyntheticSequences(), tmp_path).fit(resume=True)


# ---------------------------------------------------------------- on a GPU (skipped without one)


@no_cuda
def test_training_on_cuda_resumes_bit_identically_and_loads_on_the_cpu(tmp_path):
    config = tiny_config(device="cuda", steps=6, checkpoint_every=3)
    torch.manual_seed(123)
    full = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path / "full").fit()
    torch.manual_seed(123)
    first = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path / "split").fit(stop_at=3)
    second = Trainer(config, tiny_policy(), SyntheticSequences(), tmp_path / "split").fit(resume=True)
    assert first + second == full  # the CUDA generator's state is in the checkpoint
    assert json.loads((tmp_path / "full" / "config.json").read_text())["device"] == "cuda:0"


@no_cuda
@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_and_acts_on_cuda(method, tmp_path):
    run = tmp_path / method
    train_toy_run(run, method, device="cuda")
    policy, _ = load_policy(run, device="cuda")
    assert tensors_not_on(policy, "cuda") == []
    actions = policy.predict_action(to_device(batch_of(1), torch.device("cuda"))["obs"])
    assert all(x.is_cuda for x in actions.values())


@no_cuda
def test_bf16_and_compile_train_on_cuda(tmp_path):
    losses = Trainer(tiny_config(device="cuda", precision="bf16", compile=True, steps=3), tiny_policy(),
                     SyntheticSequences(), tmp_path).fit()
    assert all(torch.isfinite(torch.tensor(losses)))

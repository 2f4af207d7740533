"""Building blocks: U-Net, schedulers, encoders, normaliser, EMA, ModuleStack, and an overfit check."""

import numpy as np
import pytest
import torch
from torch import nn

from sheafpolicy.nn import (
    EMA,
    ConditionalUnet1D,
    ModuleStack,
    Normalizer,
    ObservationEncoder,
    ResNet18GN,
    crop_images,
    make_noise_scheduler,
    sample_with_scheduler,
)
from sheafpolicy.nn.unet import Conv1d


def test_unet_shapes_conditioning_and_divisibility():
    torch.manual_seed(0)
    net = ConditionalUnet1D(3, 5, diffusion_step_embed_dim=16, down_dims=(8, 16, 32), kernel_size=3, n_groups=4)
    x, k = torch.randn(2, 8, 3), torch.tensor([1, 7])
    out = net(x, k, torch.randn(2, 5))
    assert out.shape == x.shape
    # FiLM: the output depends on the global condition and on the diffusion step
    assert not torch.allclose(out, net(x, k, torch.randn(2, 5)))
    assert not torch.allclose(net(x, k, torch.zeros(2, 5)), net(x, torch.tensor([50, 60]), torch.zeros(2, 5)))
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(2, 6, 3), k, torch.randn(2, 5))
    with pytest.raises(ValueError, match="n_groups"):
        ConditionalUnet1D(3, 5, down_dims=(6, 16), n_groups=4)


@pytest.mark.parametrize("kernel, stride, padding, batch, length", [(5, 1, 2, 1, 16), (3, 2, 1, 2, 8), (1, 1, 0, 1, 4), (5, 1, 2, 64, 16)])
def test_conv1d_matmul_path_equals_the_convolution(kernel, stride, padding, batch, length):
    """Small inputs under vmap take the unfold + matmul path, large ones and plain calls the
    convolution; all equal F.conv1d."""
    torch.manual_seed(0)
    conv = Conv1d(6, 4, kernel, stride, padding)
    x = torch.randn(3, batch, 6, length)  # 3 members
    expected = torch.stack([torch.nn.functional.conv1d(xi, conv.weight, conv.bias, stride, padding) for xi in x])
    torch.testing.assert_close(torch.func.vmap(conv)(x), expected)
    torch.testing.assert_close(conv(x[0]), expected[0])


def test_scheduler_factory_uses_diffusers_with_dp_defaults():
    ddpm = make_noise_scheduler("ddpm", 100)
    ddim = make_noise_scheduler("ddim", 50, clip_sample=False)
    assert type(ddpm).__name__ == "DDPMScheduler" and type(ddim).__name__ == "DDIMScheduler"
    assert ddpm.config.beta_schedule == "squaredcos_cap_v2" and ddpm.config.prediction_type == "epsilon"
    assert ddpm.config.clip_sample and not ddim.config.clip_sample and ddim.config.num_train_timesteps == 50
    ddim.set_timesteps(10)
    assert len(ddim.timesteps) == 10
    with pytest.raises(ValueError, match="unknown scheduler"):
        make_noise_scheduler("euler")


def test_crop_random_and_centre():
    x = torch.arange(2 * 3 * 6 * 6, dtype=torch.float32).reshape(2, 3, 6, 6)
    centre = crop_images(x, (4, 4), random=False)
    assert torch.equal(centre, x[..., 1:5, 1:5])
    g = torch.Generator().manual_seed(0)
    crops = crop_images(x[:, None].expand(2, 50, 3, 6, 6), (4, 4), random=True, generator=g)
    assert crops.shape == (2, 50, 3, 4, 4)
    # every crop is a contiguous window of its image, and the windows vary
    tops = ((crops[..., 0, 0, 0] % 36) // 6).long()
    lefts = (crops[..., 0, 0, 0] % 6).long()
    for b in range(2):
        for t in range(50):
            i, j = int(tops[b, t]), int(lefts[b, t])
            assert torch.equal(crops[b, t], x[b, :, i : i + 4, j : j + 4])
    assert len(set(zip(tops.flatten().tolist(), lefts.flatten().tolist()))) > 3
    with pytest.raises(ValueError, match="larger"):
        crop_images(x, (7, 4), random=False)


def test_resnet_and_observation_encoder():
    torch.manual_seed(0)
    net = ResNet18GN(width=8, num_keypoints=4, feature_dim=6)
    assert net(torch.randn(2, 3, 24, 24)).shape == (2, 6)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    assert sum(isinstance(m, nn.Conv2d) for m in net.modules()) == 1 + 16 + 3 + 1  # stem, 8 blocks, 3 shortcuts, keypoints
    enc = ObservationEncoder({"ego/eef": (4,), "ego/wrist_rgb": (3, 20, 20)}, 2, 8, (16,), image_width=8, image_features=6)
    h = enc({"ego/eef": torch.randn(3, 2, 4), "ego/wrist_rgb": torch.randn(3, 2, 3, 20, 20)})
    assert h.shape == (3, 8)
    torch.testing.assert_close(h.pow(2).mean(-1), torch.ones(3), atol=2e-3, rtol=0)  # LayerNorm (eps 1e-5): fixed scale
    with pytest.raises(ValueError, match="lacks keys"):
        enc({"ego/eef": torch.randn(3, 2, 4)})


def test_normalizer_minmax_constant_dims_and_buffers():
    norm = Normalizer({"a": 2, "b": 1})
    data = {"a": np.array([[0.0, 5.0], [2.0, 5.0], [1.0, 5.0]]), "b": np.array([[-3.0], [1.0]])}
    norm.fit(data)
    y = norm.normalize("a", torch.tensor([[0.0, 5.0], [2.0, 5.0], [1.0, 5.0]]))
    torch.testing.assert_close(y, torch.tensor([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]))
    torch.testing.assert_close(norm.unnormalize("b", norm.normalize("b", torch.tensor([0.5]))), torch.tensor([0.5]))
    torch.testing.assert_close(norm.normalize("cam/rgb", torch.tensor([0.0, 1.0])), torch.tensor([-1.0, 1.0]))
    state = norm.state_dict()
    assert {"a:scale", "a:offset", "b:scale", "b:offset", "fitted"} <= set(state)
    fresh = Normalizer({"a": 2, "b": 1})
    fresh.load_state_dict(state)
    assert bool(fresh.fitted)
    torch.testing.assert_close(fresh.normalize("b", torch.tensor([1.0])), torch.tensor([1.0]))
    with pytest.raises(ValueError, match="lacks keys"):
        norm.fit({"a": data["a"]})
    with pytest.raises(ValueError, match=r"\[T>0, 2\]"):
        norm.fit({"a": np.zeros((3, 3)), "b": data["b"]})


def test_ema_decay_schedule_and_update():
    model = nn.Linear(2, 1)
    ema = EMA(model)
    assert ema.decay(0) == 0.0
    assert ema.decay(10) == pytest.approx(1 - 11 ** -0.75)
    assert ema.decay(10**9) == 0.9999
    ema.update(model)  # decay 0: a copy
    with torch.no_grad():
        model.weight.add_(1.0)
    before = ema.model.weight.clone()
    ema.update(model)
    d = 1 - 2 ** -0.75
    torch.testing.assert_close(ema.model.weight, d * before + (1 - d) * model.weight)
    assert int(ema.state_dict()["num_updates"]) == 2
    assert not any(p.requires_grad for p in ema.model.parameters())


def test_module_stack_batched_equals_loop_and_members():
    torch.manual_seed(0)
    modules = [nn.Sequential(nn.Linear(3, 4), nn.Mish()) for _ in range(3)] + [nn.Linear(5, 4)]
    stack = ModuleStack(modules)
    assert len(stack.groups) == 2  # two structures, batched separately
    inputs = [(torch.randn(6, 3),)] * 3 + [(torch.randn(6, 5),)]
    batched, looped = stack(inputs, batched=True), stack(inputs, batched=False)
    for m, (x,), b, l in zip(modules, inputs, batched, looped):
        torch.testing.assert_close(b, m(x))
        torch.testing.assert_close(l, m(x))
    torch.testing.assert_close(stack.member(2)(inputs[2][0]), modules[2](inputs[2][0]))
    sum(b.sum() for b in batched).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in stack.parameters())


@pytest.mark.slow
def test_diffusion_head_overfits_tiny_dataset_with_few_ddim_steps():
    """A U-Net trained on four trajectories reproduces each from its condition with 8 DDIM steps."""
    torch.manual_seed(0)
    t = torch.linspace(0, 1, 8)
    trajectories = torch.stack([torch.stack([torch.sin(3 * t + p), torch.cos(2 * t - p)], -1) * 0.8 for p in (0.0, 1.5, 3.0, 4.5)])
    cond = torch.eye(4)
    net = ConditionalUnet1D(2, 4, diffusion_step_embed_dim=16, down_dims=(16, 32), kernel_size=3, n_groups=4)
    train = make_noise_scheduler("ddpm", 50)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 800)
    for _ in range(800):
        x0 = trajectories.repeat(8, 1, 1)
        eps = torch.randn_like(x0)
        k = torch.randint(0, 50, (x0.shape[0],))
        loss = (net(train.add_noise(x0, eps, k), k, cond.repeat(8, 1)) - eps).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    ddim = make_noise_scheduler("ddim", 50)
    with torch.no_grad():
        out = sample_with_scheduler(ddim, lambda x, k: net(x, k, cond), torch.randn(4, 8, 2), 8)
    error = (out - trajectories).abs().mean(dim=(1, 2))
    assert float(error.max()) < 0.1, error


def test_module_stack_inference_copies_follow_the_weights():
    """Without autograd, small groups run cached standalone copies; they equal the vmapped call
    and are rebuilt after the stacked weights change (an optimiser or EMA step)."""
    torch.manual_seed(0)
    stack = ModuleStack([torch.nn.Linear(3, 2) for _ in range(2)])
    inputs = [(torch.randn(4, 3),), (torch.randn(4, 3),)]
    with torch.no_grad():
        cached = stack(inputs)
    vmapped = stack(inputs)
    for a, b in zip(cached, vmapped):
        torch.testing.assert_close(a, b)
    with torch.no_grad():
        for p in stack.parameters():
            p.add_(0.5)
        changed = stack(inputs)
    for a, b, c in zip(changed, stack(inputs), cached):
        torch.testing.assert_close(a, b)
        assert not torch.allclose(a, c)

"""Recipe options of the policy (issue 10): the residual-MLP head, raw low-dim features in the
heads' conditioning, a CDP as large as NDDP, the authors' NCDDP (``ncddp_proj``), and maps that
L_nc cannot shrink."""

import pytest
import torch

from sheafpolicy.nn import ConditionalResidualMLP, ModuleStack
from sheafpolicy.policy import METHODS, LatentToMPolicy, PolicyConfig
from sheafpolicy.policy.policy import parameter_count
from sheafpolicy.sheaf import CellularSheaf
from test_policy import make_batch, make_config, make_noise, normalizer_data


def test_mlp_head_shapes_conditioning_and_stacking():
    torch.manual_seed(0)
    head = ConditionalResidualMLP(input_dim=3, horizon=6, global_cond_dim=5, diffusion_step_embed_dim=8, width=16, n_blocks=2)
    x, cond = torch.randn(4, 6, 3), torch.randn(4, 5)
    out = head(x, torch.tensor([0, 1, 2, 3]), cond)
    assert out.shape == (4, 6, 3)
    assert not torch.allclose(out, head(x, torch.tensor([0, 1, 2, 3]), cond + 1.0))  # the condition matters
    assert not torch.allclose(out, head(x, torch.tensor(7), cond))  # so does the diffusion step
    with pytest.raises(ValueError, match=r"\[B, 6, 3\]"):
        head(torch.randn(4, 5, 3), 0, cond)
    # N agents' heads as one vmapped call equal the loop
    stack = ModuleStack([ConditionalResidualMLP(3, 6, 5, 8, 16, 2) for _ in range(3)])
    inputs = [(torch.randn(4, 6, 3), torch.randint(0, 10, (4,)), torch.randn(4, 5)) for _ in range(3)]
    for a, b in zip(stack(inputs, batched=True), stack(inputs, batched=False)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_mlp_head_and_raw_features_train_and_act_batched_like_looped(method):
    torch.manual_seed(0)
    cfg = make_config(method, n=3, head="mlp", mlp_width=16, mlp_blocks=2, raw_lowdim_to_head=True, horizon=6, n_action_steps=3)
    batched = LatentToMPolicy(cfg)
    looped = LatentToMPolicy(PolicyConfig.from_dict({**cfg.to_dict(), "batched_agents": False}))
    looped.load_state_dict(batched.state_dict())
    assert all(isinstance(batched.heads.member(i), ConditionalResidualMLP) for i in range(batched.num_members))
    batch = make_batch(cfg)
    for policy in (batched, looped):
        policy.fit_normalizer(normalizer_data(batch))
    torch.manual_seed(5)
    loss_b = batched.compute_loss(batch)["loss"]
    torch.manual_seed(5)
    loss_l = looped.compute_loss(batch)["loss"]
    torch.testing.assert_close(loss_b, loss_l, rtol=1e-4, atol=1e-5)
    loss_b.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in batched.heads.parameters())
    batched.eval(), looped.eval()
    noise = make_noise(cfg)
    a, b = batched.predict_action(batch["obs"], noise=noise), looped.predict_action(batch["obs"], noise=noise)
    for k in a:
        assert a[k].shape == (3, 3, 2)
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)


def test_raw_lowdim_features_reach_the_head_beside_the_embedding():
    """With raw_lowdim_to_head the head's condition is [h_ego, h_con, normalised obs]: widening the
    FiLM input by the flattened low-dim frames, and an observation change reaches the head even
    when the encoders' embeddings are held fixed."""
    torch.manual_seed(0)
    plain = LatentToMPolicy(make_config("nddp"))
    raw = LatentToMPolicy(make_config("nddp", raw_lowdim_to_head=True))
    head_in = lambda p: p.heads.member(0).down[0][0].film[1].in_features  # noqa: E731
    assert head_in(raw) - head_in(plain) == 2 * (3 + 4)  # n_obs_steps x (ego/eef 3 + con/state 4)
    batch = make_batch(make_config("nddp"))
    raw.fit_normalizer(normalizer_data(batch))
    raw.eval()
    for enc in (raw.ego_encoders, raw.con_encoders):  # constant embeddings: only the raw path can carry obs
        for p in enc.parameters():
            p.data.zero_()
    noise = make_noise(raw.cfg)
    shifted = {a: {k: v + 0.5 for k, v in o.items()} for a, o in batch["obs"].items()}
    h0, h1 = raw.encode(batch["obs"], train=False)[1], raw.encode(shifted, train=False)[1]
    torch.testing.assert_close(h0[0], h1[0])
    a0, a1 = raw.predict_action(batch["obs"], noise=noise), raw.predict_action(shifted, noise=noise)
    assert not torch.allclose(a0["arm0"], a1["arm0"])
    # the per-agent module conditions the same way
    torch.testing.assert_close(raw.agent(0).act(batch["obs"]["arm0"], noise=noise["arm0"]), a0["arm0"], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("head", ["unet", "mlp"])
def test_cdp_matched_to_nddp_has_nddp_parameter_count(head):
    fields = dict(horizon=8, n_action_steps=4, down_dims=(32, 64), n_groups=8, ego_dim=32, con_dim=32, encoder_hidden=(128,),
                  diffusion_step_embed_dim=64, head=head, mlp_width=64)
    nddp = parameter_count(LatentToMPolicy(make_config("nddp", **fields)))
    cdp = LatentToMPolicy(make_config("cdp", **fields))
    matched = LatentToMPolicy(make_config("cdp", cdp_match_nddp=True, **fields))
    assert parameter_count(cdp) < 0.8 * nddp  # the plain CDP is smaller (one head for the joint action)
    assert abs(parameter_count(matched) - nddp) / nddp < 0.03
    assert matched.head_widths != cdp.head_widths
    with pytest.raises(ValueError, match="option of method 'cdp'"):
        make_config("nddp", cdp_match_nddp=True)


def test_ncddp_proj_is_the_authors_variant():
    torch.manual_seed(0)
    cfg = make_config("ncddp_proj", n=3, nc_projection_dim=5)
    assert cfg.nc_weight == 0.01 and make_config("ncddp").nc_weight == 1.0  # the authors' weight is the default
    policy = LatentToMPolicy(cfg)
    batch = make_batch(cfg)
    policy.fit_normalizer(normalizer_data(batch))
    out = policy.compute_loss(batch)
    # L_nc compares the projections P_u h_u ...
    h = policy.encode(batch["obs"])[1]
    projected = policy.consensus_features(h)
    assert [p.shape[-1] for p in projected] == [5, 5, 5] and policy.sheaf.node_dims == [5, 5, 5]
    expected = sum(((projected[u] - projected[v]) ** 2).sum(-1).mean() for u, v in cfg.edges) / 5
    torch.testing.assert_close(out["nc"], expected)
    torch.testing.assert_close(out["loss"], out["diffusion"] + 0.01 * out["nc"])
    # ... and the heads see the unprojected embedding (d_ego + d_con = 16 wide), not the projection
    assert policy.heads.member(0).down[0][0].film[1].in_features == cfg.diffusion_step_embed_dim + 16
    out["nc"].backward()
    assert policy.nc_projections.groups[0].parameters().__next__().grad.abs().sum() > 0
    with pytest.raises(ValueError, match="only method 'ncddp_proj'"):
        make_config("ncddp", nc_projection_dim=4)


@pytest.mark.parametrize("method", ["ncddp", "ncddp_proj", "latenttom", "latenttom_sl"])
@pytest.mark.parametrize("maps", ["diagonal", "general"])
def test_shrinkable_maps_are_refused_for_the_consensus_loss(method, maps):
    with pytest.raises(ValueError, match=f"restriction_maps='{maps}' can shrink to zero"):
        make_config(method, restriction_maps=maps)
    make_config("nddp", restriction_maps=maps)  # no L_nc, no sheaf: nothing to refuse


def test_training_cannot_zero_the_consensus_loss_by_shrinking_the_maps():
    """Minimise L_nc over the maps alone for fixed, disagreeing embeddings: unconstrained diagonal
    maps shrink towards zero and take L_nc with them (why they are refused); the orthogonal maps a
    policy may learn keep F F^T = I and L_nc stays near its start (the Procrustes bound)."""
    from sheafpolicy.graph import AgentGraph
    from sheafpolicy.policy import losses

    g = torch.Generator().manual_seed(0)
    h = [torch.nn.functional.layer_norm(torch.randn(256, 6, generator=g), (6,)) for _ in range(2)]
    graph = AgentGraph(torch.tensor([[0], [1]]), num_nodes=2)
    final = {}
    for kind in ("diagonal", "orthogonal"):
        sheaf = CellularSheaf(graph, node_dim=6, maps=kind)
        optimizer = torch.optim.Adam(sheaf.parameters(), lr=0.05)
        start = losses.consensus_loss(sheaf, h).item()
        for _ in range(60):
            loss = losses.consensus_loss(sheaf, h)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        final[kind] = losses.consensus_loss(sheaf, h).item() / start
        if kind == "orthogonal":
            f_u, f_v = sheaf.restriction_maps()
            torch.testing.assert_close(f_u[0] @ f_u[0].T, torch.eye(6), atol=1e-4, rtol=0)
    assert final["diagonal"] < 0.05
    assert final["orthogonal"] > 0.5

    # and inside a policy: L_nc-only training with orthogonal maps keeps them orthonormal
    torch.manual_seed(0)
    cfg = make_config("ncddp", restriction_maps="orthogonal")
    policy = LatentToMPolicy(cfg)
    batch = make_batch(cfg, b=16)
    policy.fit_normalizer(normalizer_data(batch))
    optimizer = torch.optim.Adam(policy.sheaf.parameters(), lr=0.05)
    for _ in range(20):
        loss = policy.compute_loss(batch)["nc"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    f_u, _ = policy.sheaf.restriction_maps()
    torch.testing.assert_close(f_u[0] @ f_u[0].T, torch.eye(f_u.shape[1]), atol=1e-4, rtol=0)

"""LatentToMPolicy: the five methods, the inference API, batching, SL consensus, message drops,
and short trainings for the ToM / confidence / collapse properties."""

import json

import pytest
import torch

from sheafpolicy.policy import METHODS, AgentPolicy, LatentToMPolicy, PolicyConfig
from sheafpolicy.policy import losses

TINY = dict(
    horizon=8, n_obs_steps=2, n_action_steps=4, ego_dim=8, con_dim=8, encoder_hidden=(16,), image_width=8,
    image_features=8, num_keypoints=4, down_dims=(8, 16), n_groups=4, diffusion_step_embed_dim=8,
    num_train_timesteps=20, num_inference_steps=4, tom_hidden=(16,), confidence_hidden=8,
)


def make_config(method="latenttom", n=2, edges=None, image=False, **overrides):
    agents = [f"arm{i}" for i in range(n)]
    shapes = {a: {"ego/eef": (3,), "con/state": (4,)} for a in agents}
    if image:
        shapes[agents[0]]["con/camera_rgb"] = (12, 12, 3)
    edges = [[i, i + 1] for i in range(n - 1)] if edges is None else edges
    return PolicyConfig(method=method, agents=agents, edges=edges, obs_shapes=shapes,
                        action_dims={a: 2 for a in agents}, **{**TINY, **overrides})


def make_batch(cfg, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {}
    for a in cfg.agents:
        obs[a] = {}
        for k, s in cfg.obs_shapes[a].items():
            if k.endswith("rgb"):
                obs[a][k] = torch.randint(0, 256, (b, cfg.n_obs_steps, *s), generator=g, dtype=torch.uint8)
            else:
                obs[a][k] = torch.randn(b, cfg.n_obs_steps, *s, generator=g)
    action = {a: torch.randn(b, cfg.horizon, cfg.action_dims[a], generator=g) for a in cfg.agents}
    return {"obs": obs, "action": action}


def make_noise(cfg, b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {a: torch.randn(b, cfg.horizon, cfg.action_dims[a], generator=g) for a in cfg.agents}


def normalizer_data(batch):
    obs = {a: {k: v.reshape(-1, v.shape[-1]) for k, v in o.items() if not k.endswith("rgb")} for a, o in batch["obs"].items()}
    return {"obs": obs, "action": {a: v.reshape(-1, v.shape[-1]) for a, v in batch["action"].items()}}


EXPECTED_TERMS = {
    "cdp": set(), "nddp": set(), "ncddp": {"nc"}, "ncddp_proj": {"nc"},
    "latenttom": {"nc", "tom", "conf"}, "latenttom_sl": {"nc", "tom", "conf"},
}


@pytest.mark.parametrize("method", METHODS)
def test_every_method_trains_and_acts(method):
    torch.manual_seed(0)
    cfg = make_config(method, n=3, image=method in ("cdp", "latenttom"))
    policy = LatentToMPolicy(cfg)
    batch = make_batch(cfg)
    policy.fit_normalizer(normalizer_data(batch))
    out = policy.compute_loss(batch)
    assert EXPECTED_TERMS[method] <= set(out) and "loss" in out and "diffusion" in out
    assert not ({"nc", "tom", "conf"} - EXPECTED_TERMS[method]) & set(out)
    out["loss"].backward()
    grads = [p.grad for p in policy.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    policy.eval()
    actions = policy.predict_action(batch["obs"])
    assert {a: tuple(x.shape) for a, x in actions.items()} == {a: (3, cfg.n_action_steps, 2) for a in cfg.agents}
    assert all(torch.isfinite(x).all() for x in actions.values())


def test_config_json_round_trip_and_validation():
    cfg = make_config("latenttom_sl", n=3, image=True, con_dim={"arm0": 8, "arm1": 6, "arm2": 8}, restriction_maps="orthogonal")
    again = PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    paper = PolicyConfig.from_preset("paper", **{k: getattr(cfg, k) for k in ("method", "agents", "edges", "obs_shapes", "action_dims")})
    assert paper.down_dims == (512, 1024, 2048) and paper.image_width == 64
    with pytest.raises(ValueError, match="unknown fields"):
        PolicyConfig.from_dict({**cfg.to_dict(), "colour": 1})
    with pytest.raises(ValueError, match="unknown method"):
        make_config("mappo")
    with pytest.raises(ValueError, match="'con/'"):
        PolicyConfig(method="latenttom", agents=["arm0", "arm1"], edges=[[0, 1]],
                     obs_shapes={"arm0": {"ego/eef": (3,)}, "arm1": {"ego/eef": (3,)}}, action_dims={"arm0": 2, "arm1": 2})
    with pytest.raises(ValueError, match="divisible"):
        make_config(horizon=9, n_action_steps=2)
    with pytest.raises(ValueError, match="distinct agent indices"):
        make_config(edges=[[0, 0]])


def test_normalizer_is_in_the_state_dict_and_reloads():
    torch.manual_seed(0)
    cfg = make_config("latenttom")
    policy = LatentToMPolicy(cfg).eval()
    batch = make_batch(cfg)
    policy.fit_normalizer(normalizer_data(batch))
    state = policy.state_dict()
    assert "normalizer.arm0/ego/eef:scale" in state and bool(state["normalizer.fitted"])
    fresh = LatentToMPolicy(cfg).eval()
    fresh.load_state_dict(state)
    noise = make_noise(cfg)
    a, b = policy.predict_action(batch["obs"], noise=noise), fresh.predict_action(batch["obs"], noise=noise)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    with pytest.raises(ValueError, match="lacks agent"):
        policy.fit_normalizer({"obs": {}, "action": {}})


@pytest.mark.parametrize("method", ["cdp", "latenttom_sl"])
def test_batched_agents_equal_the_per_agent_loop(method):
    torch.manual_seed(0)
    cfg = make_config(method, n=3, image=True)
    batched = LatentToMPolicy(cfg)
    looped = LatentToMPolicy(PolicyConfig.from_dict({**cfg.to_dict(), "batched_agents": False}))
    looped.load_state_dict(batched.state_dict())
    batch = make_batch(cfg)
    torch.manual_seed(5)
    out_b = batched.compute_loss(batch)
    torch.manual_seed(5)
    out_l = looped.compute_loss(batch)
    for k in out_b:
        torch.testing.assert_close(out_b[k], out_l[k], rtol=1e-4, atol=1e-5)
    out_b["loss"].backward()
    out_l["loss"].backward()
    for (name, p), q in zip(batched.named_parameters(), looped.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-3, atol=1e-5, msg=name)
    batched.eval(), looped.eval()
    noise = make_noise(cfg)
    a, b = batched.predict_action(batch["obs"], noise=noise), looped.predict_action(batch["obs"], noise=noise)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)


def test_agent_module_acts_like_the_joint_policy():
    torch.manual_seed(0)
    cfg = make_config("latenttom", n=3, image=True)
    policy = LatentToMPolicy(cfg).eval()
    batch = make_batch(cfg)
    noise = make_noise(cfg)
    joint = policy.predict_action(batch["obs"], noise=noise)
    h_ego, h_con = policy.encode(batch["obs"])
    for i, a in enumerate(cfg.agents):
        agent = policy.agent(a)
        e, c = agent.encode(batch["obs"][a])
        torch.testing.assert_close(e, h_ego[i]), torch.testing.assert_close(c, h_con[i])
        torch.testing.assert_close(agent.act(batch["obs"][a], noise=noise[a]), joint[a], rtol=1e-4, atol=1e-5)
        estimates = agent.predict_neighbours(c)
        assert set(estimates) == {cfg.agents[j] for j in policy.graph.neighbors(i)}
        assert all(x.shape == (3, cfg.ego_dim) for x in estimates.values())
        assert agent.confidence(c).shape == (3,)
    with pytest.raises(ValueError, match="centralized"):
        LatentToMPolicy(make_config("cdp")).agent(0)


@pytest.mark.parametrize("method, overrides", [
    ("latenttom_sl", dict(n=3, edges=[[0, 1], [1, 2], [0, 2]], restriction_maps="orthogonal", image=True)),
    ("latenttom_sl", dict(n=3, tom_predictor="shared", sl_confidence_weighted=True, raw_lowdim_to_head=True)),
    ("latenttom", dict(n=3, con_dim={"arm0": 6, "arm1": 8, "arm2": 5}, restriction_maps="orthogonal", edge_dim=4)),
    ("latenttom_sl", dict(n=3, con_dim={"arm0": 6, "arm1": 8, "arm2": 5}, restriction_maps="projection", edge_dim=4)),
    ("ncddp", dict(n=2, head="mlp", mlp_width=16, mlp_blocks=1)),
    ("nddp", dict(n=2)),
])
def test_an_agent_rebuilt_from_the_config_holds_only_its_own_weights(method, overrides):
    """AgentPolicy.build lays out agent i's modules from the config alone; policy.agent(i)'s weights
    fill them exactly (strict), and the result acts, predicts and runs SL rounds like the original."""

    torch.manual_seed(0)
    n = overrides.pop("n")
    image = overrides.pop("image", False)
    cfg = make_config(method, n=n, image=image, **overrides)
    policy = LatentToMPolicy(cfg).eval()
    batch = make_batch(cfg)
    policy.fit_normalizer(normalizer_data(batch))
    noise = make_noise(cfg)
    for i, a in enumerate(cfg.agents):
        original = policy.agent(i)
        rebuilt = AgentPolicy.build(cfg, a)
        rebuilt.load_state_dict(original.state_dict(), strict=True)
        keys = set(rebuilt.state_dict())
        assert not any(k.startswith("normalizer.") and not k.startswith(f"normalizer.{a}/") for k in keys if k != "normalizer.fitted")
        neighbours = policy.graph.neighbors(i)
        assert {k.split(".")[1] for k in keys if k.startswith("tom.")} == ({str(v) for v in neighbours} if cfg.tom_predictor == "per_edge" and method.startswith("latenttom") else set())
        if "sheaf.maps.fixed" in keys:  # the maps of its own edges only
            assert rebuilt.state_dict()["sheaf.maps.fixed"].shape[1] == len(neighbours)
        torch.testing.assert_close(rebuilt.act(batch["obs"][a], noise=noise[a]), original.act(batch["obs"][a], noise=noise[a]))
        h_ego, h_con = rebuilt.encode(batch["obs"][a])
        torch.testing.assert_close(rebuilt.act(batch["obs"][a], noise=noise[a], h_con=h_con, h_ego=h_ego),
                                   original.act(batch["obs"][a], noise=noise[a]))
        if method.startswith("latenttom"):
            torch.testing.assert_close(rebuilt.predict_neighbours(h_con), original.predict_neighbours(h_con))
    with pytest.raises(ValueError, match="unknown agent 'arm9'"):
        AgentPolicy.build(cfg, "arm9")


def test_decentralized_confidence_weighted_rounds_equal_the_joint_exchange():
    """Each agent's rounds with w = 1 - c from its embedding before the first round give exchange's result."""
    torch.manual_seed(0)
    cfg = make_config("latenttom_sl", n=3, edges=[[0, 1], [1, 2], [0, 2]], sl_steps=3, sl_eta=0.3,
                      sl_confidence_weighted=True, restriction_maps="orthogonal")
    policy = LatentToMPolicy(cfg).eval()
    for p in policy.sheaf.parameters():
        p.data.normal_()
    h = [torch.randn(2, 8) for _ in range(3)]
    direct = policy.exchange(h)
    agents = [policy.agent(i) for i in range(3)]
    weights = [ag.consensus_weight(h[i]) for i, ag in enumerate(agents)]
    assert all(w is not None and w.shape == (2,) for w in weights)
    state = list(h)
    for _ in range(cfg.sl_steps):
        state = [ag.consensus_step(state[i], {j: state[j] for j in ag.neighbours}, weights[i]) for i, ag in enumerate(agents)]
    for x, y in zip(direct, state):
        torch.testing.assert_close(x, y)


def test_auto_sl_eta_converges_where_a_fixed_step_diverges():
    """sl_eta="auto": the sheaf's stable_eta, on a complete graph with perturbed (learned) orthogonal maps
    where a fixed step of 0.7 diverges; each exchange round lowers the disagreement energy, and agents
    split off the policy carry the resolved number (an agent alone holds too little of the sheaf)."""
    torch.manual_seed(0)
    cfg = make_config("latenttom_sl", n=4, edges=[[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], sl_steps=1,
                      sl_eta="auto", restriction_maps="orthogonal")
    policy = LatentToMPolicy(cfg).eval()
    for p in policy.sheaf.parameters():
        p.data.normal_()
    eta = policy.consensus_eta()
    assert 0.7 >= 2.0 / policy.sheaf.lambda_max() > eta > 0  # 0.7 is unstable here, the auto step is not
    with pytest.raises(ValueError, match="unstable"):
        policy.sheaf.diffuse(policy.sheaf.pack([torch.randn(2, 8) for _ in range(4)]), 1, 0.7)
    h = [torch.randn(2, 8) for _ in range(4)]
    energies = []
    for _ in range(20):
        energies.append(float(policy.sheaf.energy(policy.sheaf.pack(h)).detach().sum()))
        h = policy.exchange(h)
    assert all(b < a for a, b in zip(energies, energies[1:])) and energies[-1] < 0.1 * energies[0]
    agents = [policy.agent(i) for i in range(4)]
    assert {ag.cfg.sl_eta for ag in agents} == {eta}
    stepped = [ag.consensus_step(h[i], {j: h[j] for j in ag.neighbours}) for i, ag in enumerate(agents)]
    for x, y in zip(policy.exchange(h), stepped):
        torch.testing.assert_close(x, y)
    with pytest.raises(ValueError, match="sl_eta='auto' needs the whole sheaf"):
        AgentPolicy.build(cfg, 0).consensus_step(h[0], {1: h[1]})
    with pytest.raises(ValueError, match="sl_eta must be a positive finite number or 'auto', got 'fast'"):
        make_config("latenttom_sl", sl_eta="fast")


def test_sl_with_many_steps_conditions_every_agent_on_the_average():
    """latenttom_sl with T -> infinity (identity maps, connected graph) = every agent acting on mean_u h_u^con."""
    torch.manual_seed(0)
    cfg = make_config("latenttom_sl", n=4, edges=[[0, 1], [1, 2], [2, 3], [0, 2]], sl_steps=400, sl_eta=0.2)
    policy = LatentToMPolicy(cfg).eval()
    batch = make_batch(cfg)
    noise = make_noise(cfg)
    actions = policy.predict_action(batch["obs"], noise=noise)
    _, h_con = policy.encode(batch["obs"])
    average = torch.stack(h_con).mean(0)
    assert float((h_con[0] - average).abs().max()) > 1e-2  # the agents did disagree
    for a in cfg.agents:
        expected = policy.agent(a).act(batch["obs"][a], h_con=average, noise=noise[a])
        torch.testing.assert_close(actions[a], expected, rtol=1e-4, atol=1e-5)


def test_message_rounds_match_diffusion_and_drops_use_the_last_message():
    torch.manual_seed(0)
    cfg = make_config("latenttom_sl", n=3, sl_steps=3, sl_eta=0.3)
    policy = LatentToMPolicy(cfg).eval()
    h = [torch.randn(2, 8) for _ in range(3)]
    direct = policy.exchange(h)
    hooked = policy.exchange(h, message_hook=lambda r, msgs: msgs)
    for x, y in zip(direct, hooked):
        torch.testing.assert_close(x, y)
    # decentralized: each agent runs its own rounds with what it received
    agents = [policy.agent(i) for i in range(3)]
    state = list(h)
    for _ in range(cfg.sl_steps):
        state = [ag.consensus_step(state[i], {j: state[j] for j in ag.neighbours}) for i, ag in enumerate(agents)]
    for x, y in zip(direct, state):
        torch.testing.assert_close(x, y)
    # drops: arm1 -> arm0 fails in the second call, so arm0 uses arm1's last message of the first call
    one_round = PolicyConfig.from_dict({**cfg.to_dict(), "sl_steps": 1})
    policy = LatentToMPolicy(one_round).eval()
    policy.load_state_dict(LatentToMPolicy(one_round).state_dict())
    policy.reset()
    policy.exchange(h, message_hook=lambda r, msgs: msgs)
    new = [x + 1.0 for x in h]
    out = policy.exchange(new, message_hook=lambda r, msgs: {k: m for k, m in msgs.items() if k != (1, 0)})
    torch.testing.assert_close(out[0], new[0] - 0.3 * (new[0] - h[1]))
    torch.testing.assert_close(out[1], new[1] - 0.3 * ((new[1] - new[0]) + (new[1] - new[2])))
    # after reset, a never-received message means the edge is skipped
    policy.reset()
    out = policy.exchange(new, message_hook=lambda r, msgs: {k: m for k, m in msgs.items() if k != (1, 0)})
    torch.testing.assert_close(out[0], new[0])
    with pytest.raises(ValueError, match="do not exist"):
        policy.exchange(new, message_hook=lambda r, msgs: {(0, 2): new[0]})


def test_confidence_weighted_sl_moves_the_less_confident_agent_more():
    torch.manual_seed(0)
    cfg = make_config("latenttom_sl", sl_confidence_weighted=True, sl_steps=1, sl_eta=0.5)
    policy = LatentToMPolicy(cfg).eval()
    with torch.no_grad():
        bias = policy.confidence_heads.groups[0].get_parameter("bias")
        bias.copy_(torch.tensor([[4.0], [-4.0]]))  # arm0 confident, arm1 not
        policy.confidence_heads.groups[0].get_parameter("weight").zero_()
    h = [torch.zeros(1, 8), torch.ones(1, 8)]
    out = policy.exchange(h)
    moved = [float((o - x).abs().mean()) for o, x in zip(out, h)]
    assert moved[1] > 10 * moved[0] > 0


def test_heterogeneous_agents_with_rectangular_maps():
    torch.manual_seed(0)
    cfg = make_config("latenttom_sl", n=3, con_dim={"arm0": 8, "arm1": 6, "arm2": 8}, ego_dim={"arm0": 8, "arm1": 4, "arm2": 8},
                      restriction_maps="orthogonal", edge_dim=4)
    cfg.obs_shapes["arm2"]["ego/extra"] = (5,)
    cfg = PolicyConfig.from_dict(cfg.to_dict())
    policy = LatentToMPolicy(cfg)
    assert len(policy.con_encoders.groups) == 2 and len(policy.ego_encoders.groups) == 3
    batch = make_batch(cfg)
    out = policy.compute_loss(batch)
    out["loss"].backward()
    assert policy.sheaf.maps is not None and any(p.grad is not None for p in policy.sheaf.parameters())
    policy.eval()
    actions = policy.predict_action(batch["obs"])
    assert all(x.shape == (3, cfg.n_action_steps, 2) for x in actions.values())


def test_tom_predictor_input_target_and_gradient_path():
    """(1) psi_{u->v} never sees h_v^ego; (2) the target is detached; (3) L_tom trains u's consensus encoder."""
    torch.manual_seed(0)
    cfg = make_config("latenttom", n=3)
    policy = LatentToMPolicy(cfg)
    batch = make_batch(cfg)
    h_ego, h_con = policy.encode(batch["obs"])
    predictions = policy.predict_neighbour_ego(h_con)
    ego_grads = torch.autograd.grad(sum(p.sum() for p in predictions), h_ego, allow_unused=True)
    assert all(g is None for g in ego_grads)  # (1)
    out = policy.compute_loss(batch)
    policy.zero_grad()
    out["tom"].backward()
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for p in policy.ego_encoders.parameters())  # (2)
    for p in policy.con_encoders.parameters():  # (3): every agent's slice of the stacked weights
        if p.dim() > 1:
            assert all(float(p.grad[i].abs().sum()) > 0 for i in range(cfg.num_agents))


def test_shared_tom_predictor_is_conditioned_on_the_pair():
    torch.manual_seed(0)
    cfg = make_config("latenttom", n=3, edges=[[0, 1], [1, 2], [0, 2]], tom_predictor="shared")
    policy = LatentToMPolicy(cfg)
    batch = make_batch(cfg)
    out = policy.compute_loss(batch)
    out["tom"].backward()
    assert policy.tom.mlp[0].weight.grad.abs().sum() > 0
    h = torch.randn(3, cfg.con_dim)
    assert not torch.allclose(policy.tom(h, 0, 1), policy.tom(h, 0, 2))  # one network, told whom it predicts
    agent = policy.eval().agent(0)
    estimates = agent.predict_neighbours(h)
    torch.testing.assert_close(estimates["arm2"], policy.tom(h, 0, 2))


# ----------------------------------------------------------------------------- short trainings
def scene_batch(cfg, b, generator, noisy_agent=None, noise_std=0.0):
    """A shared scene s; each agent's ego state and action depend on s; con/state is a view of s
    (corrupted with Gaussian noise for ``noisy_agent``)."""
    s = torch.randn(b, 1, 4, generator=generator).expand(b, cfg.n_obs_steps, 4)
    obs, action = {}, {}
    for i, a in enumerate(cfg.agents):
        con = s.clone()
        if i == noisy_agent:
            con = con + noise_std * torch.randn(con.shape, generator=generator)
        obs[a] = {"ego/eef": torch.tanh(s[..., i : i + 3] * (1 + i)), "con/state": con}
        action[a] = s[:, :1, i : i + 2].expand(b, cfg.horizon, 2).contiguous()
    return {"obs": obs, "action": action}


def test_noisy_consensus_view_gets_lower_confidence():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = make_config("latenttom")
    policy = LatentToMPolicy(cfg)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(120):
        out = policy.compute_loss(scene_batch(cfg, 64, g, noisy_agent=1, noise_std=1.5))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    policy.eval()
    with torch.no_grad():
        _, h_con = policy.encode(scene_batch(cfg, 256, g, noisy_agent=1, noise_std=1.5)["obs"])
        c = torch.sigmoid(policy.confidence_logits(h_con)).mean(0)
    assert float(c[1]) < float(c[0]) - 0.05, c


def _consensus_variance(use_tom: bool) -> tuple[float, float]:
    """Train the consensus encoders on L_nc (+ L_tom) with the default weights. Each agent's
    consensus view is the shared scene ``s`` plus a larger agent-specific nuisance (local cameras);
    each agent's ego state is a function of ``s``. Returns the variance of h^con across samples
    (mean over agents and coordinates) before and after."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = make_config("latenttom")
    policy = LatentToMPolicy(cfg)

    def views(b):
        s = torch.randn(b, 1, 2, generator=g).expand(b, 2, 2)
        ego = torch.cat([s, s[..., :1] * s[..., 1:]], dim=-1)
        return {
            a: {"con/state": torch.cat([s, 3.0 * torch.randn(b, 1, 2, generator=g).expand(b, 2, 2)], -1), "ego/eef": ego}
            for a in cfg.agents
        }

    def variance():
        with torch.no_grad():
            _, h_con = policy.encode(views(512))
        return float(torch.stack(h_con).var(dim=1).mean())

    start = variance()
    params = list(policy.con_encoders.parameters()) + (list(policy.tom.parameters()) if use_tom else [])
    opt = torch.optim.Adam(params, lr=1e-2)
    for _ in range(150):
        h_ego, h_con = policy.encode(views(128))
        loss = cfg.nc_weight * losses.consensus_loss(policy.sheaf, h_con)
        if use_tom:
            errors = losses.tom_errors(policy.predict_neighbour_ego(h_con), [h_ego[v] for v in policy.pairs[1].tolist()])
            loss = loss + cfg.tom_weight * losses.tom_loss(errors)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return start, variance()


def test_consensus_loss_alone_collapses_and_tom_prevents_it():
    start, collapsed = _consensus_variance(use_tom=False)
    _, kept = _consensus_variance(use_tom=True)
    assert collapsed < 0.02 * start, (start, collapsed)  # a constant embedding
    assert kept > 0.15 * start and kept > 10 * collapsed, (start, kept, collapsed)

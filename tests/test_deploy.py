"""Decentralized deployment: wire format, transport, agent folders, and one process per agent on
loopback (equivalence with eval, killed / restarted agents, faulty links). Every process a test
starts is stopped by its pid (``AgentProcesses``) and checked gone."""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
import zmq

from sheafpolicy.deploy.faults import LinkFault, ProcessFault, parse_links, parse_process_faults
from sheafpolicy.deploy.messages import HEADER, Kind, Message, MessageError, decode, encode
from sheafpolicy.deploy.transport import Transport, ZmqTransport

AGENTS2 = ["arm0", "arm1"]


# ---------------------------------------------------------------- tiny trained runs of any task


class ShapedSequences(torch.utils.data.Dataset):
    """Random items shaped like ``meta``'s task (the batch layout of docs/architecture.md)."""

    def __init__(self, meta: dict, horizon: int, n_obs: int, n: int = 16, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self._meta = meta
        self.items = [{
            "obs": {a: {k: torch.randn(n_obs, *s, generator=g) for k, s in meta["obs_shapes"][a].items()} for a in meta["agents"]},
            "action": {a: 0.3 * torch.randn(horizon, meta["action_dims"][a], generator=g) for a in meta["agents"]},
        } for _ in range(n)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int):
        return self.items[i]

    def meta(self) -> dict:
        return self._meta

    def normalizer_data(self) -> dict:
        agents = self._meta["agents"]
        return {"obs": {a: {k: torch.cat([it["obs"][a][k] for it in self.items]) for k in self._meta["obs_shapes"][a]} for a in agents},
                "action": {a: torch.cat([it["action"][a] for it in self.items]) for a in agents}}


def tiny_run(run_dir: Path, task: str, options: dict, method: str = "latenttom_sl", edges=None, **policy) -> Path:
    """A run directory as `sheafpolicy train` leaves it (2 steps on random data shaped like ``task``)."""
    from test_train import TOY_POLICY, tiny_config

    from sheafpolicy.envs import make
    from sheafpolicy.train import Trainer
    from sheafpolicy.train.build import build_policy

    env = make(task, **options)
    agents = list(env.possible_agents)
    meta = {"task": task, "options": options, "agents": agents, "edges": edges,
            "obs_shapes": {a: {k: list(sp.shape) for k, sp in env.observation_space(a).items()} for a in agents},
            "action_dims": {a: int(env.action_space(a).shape[0]) for a in agents}}
    env.close()
    settings = {**TOY_POLICY, **policy}
    dataset = ShapedSequences(meta, settings["horizon"], settings.get("n_obs_steps", 2))
    config = tiny_config(steps=2, warmup_steps=1, method=method, policy=settings)
    torch.manual_seed(0)
    built = build_policy(config, meta)
    built.fit_normalizer(dataset.normalizer_data())
    Trainer(config, built, dataset, run_dir, extra_state={"policy_config": built.cfg.to_dict(), "dataset_meta": meta}).fit()
    return run_dir


@pytest.fixture(scope="module")
def run2(tmp_path_factory) -> Path:
    return tiny_run(tmp_path_factory.mktemp("run2"), "pusht2", {"max_steps": 12})


@pytest.fixture(scope="module")
def export2(run2, tmp_path_factory) -> Path:
    from sheafpolicy.deploy.export import export_agents

    out = tmp_path_factory.mktemp("export2") / "deploy"
    export_agents(run2, out)
    return out


# ---------------------------------------------------------------- the wire format


def test_messages_round_trip_as_raw_little_endian_bytes():
    for array in (np.arange(6, dtype=np.float32).reshape(1, 6), np.zeros((0,), np.float32), np.full((4, 4, 3), 7, np.uint8),
                  np.array([1.5, -2.0], dtype=">f8"), np.arange(3, dtype=np.int64)):
        m = Message(Kind.CONSENSUS, "arm0", "arm1", "h_con", array, episode=100_003, step=14, round=2)
        frame = encode(m)
        assert len(frame) == HEADER.size + array.nbytes
        back = decode(frame)
        assert (back.kind, back.sender, back.receiver, back.key, back.episode, back.step, back.round) == (
            Kind.CONSENSUS, "arm0", "arm1", "h_con", 100_003, 14, 2)
        assert back.array.shape == array.shape and back.array.dtype == array.dtype.newbyteorder("<")
        np.testing.assert_array_equal(back.array, array)
    frame = encode(Message(Kind.CHUNK, "arm0", "sim", "action", np.ones((2, 3), np.float32)))
    assert frame[108:112] == np.float32(1).tobytes() == b"\x00\x00\x80\x3f"  # little-endian on the wire
    for bad, match in ((b"XXXX" + frame[4:], "not a sheafpolicy message"), (frame[:-1], "payload of 23 bytes"),
                       (frame[:50], "shorter than the 108-byte header"), (frame[:5] + b"\x09" + frame[6:], "unknown message kind")):
        with pytest.raises(MessageError, match=match):
            decode(bad)
    with pytest.raises(MessageError, match="cannot be sent"):
        encode(Message(Kind.CHUNK, "a", "b", "x", np.zeros(2, np.complex64)))
    with pytest.raises(MessageError, match="at most 16"):
        encode(Message(Kind.CHUNK, "a" * 17, "b", "x", np.zeros(2, np.float32)))


# ---------------------------------------------------------------- the transport


def _endpoints(*names):
    from sheafpolicy.deploy.launcher import free_endpoints

    return free_endpoints(list(names))


def _recv_all(transport, timeout=0.3):
    got, end = [], time.monotonic() + timeout
    while (packet := transport.recv(max(0.0, end - time.monotonic()))) is not None:
        got.append(packet)
    return got


def test_the_receiver_drops_and_counts_packets_from_non_neighbours_and_malformed_frames():
    ep = _endpoints("arm0", "arm1", "arm2")
    arm0 = ZmqTransport("arm0", ep["arm0"], {}, accept=["sim", "arm1"])
    arm1 = ZmqTransport("arm1", ep["arm1"], {"arm0": ep["arm0"]}, accept=["arm0"])
    arm2 = ZmqTransport("arm2", ep["arm2"], {"arm0": ep["arm0"]}, accept=["arm0"])  # knows the address, is no neighbour
    raw = arm0.context.socket(zmq.PUSH)
    try:
        raw.connect(ep["arm0"])
        assert arm1.wait_connected("arm0", 5.0) and arm2.wait_connected("arm0", 5.0)
        h = np.ones((1, 4), np.float32)
        assert arm2.send("arm0", [Message(Kind.CONSENSUS, "arm2", "arm0", "h_con", h)])
        assert arm2.send("arm0", [Message(Kind.CONSENSUS, "arm1", "arm0", "h_con", h)])  # a forged sender name
        assert arm1.send("arm0", [Message(Kind.CONSENSUS, "arm1", "arm3", "h_con", h)])  # addressed to another
        raw.send_multipart([b"not a message"])
        assert arm1.send("arm0", [Message(Kind.CONSENSUS, "arm1", "arm0", "h_con", 2 * h, step=3, round=1)])
        got = _recv_all(arm0, 1.0)
        # the allow-list is by name: a forged "arm1" gets through the transport (docs/deploy.md: CURVE keys)
        assert sorted((p[0].sender, p[0].step) for p in got) == [("arm1", -1), ("arm1", 3)]  # inboxes fair-queue senders
        assert arm0.counts["not_neighbour"] == 1 and arm0.counts["wrong_receiver"] == 1 and arm0.counts["malformed"] == 1
        assert arm0.counts["received_packets"] == 2
    finally:
        raw.close(linger=0)
        for t in (arm1, arm2, arm0):
            t.close()


def test_link_faults_drop_and_delay_in_the_transport():
    ep = _endpoints("arm0", "arm1")
    arm1 = ZmqTransport("arm1", ep["arm1"], {}, accept=["arm0"])
    arm0 = ZmqTransport("arm0", ep["arm0"], {"arm1": ep["arm1"]}, accept=["arm1"], links={"arm1": LinkFault(delay=0.05, drop=0.5)})
    try:
        assert arm0.wait_connected("arm1", 5.0)
        arm0.start_episode(7)
        sent = time.monotonic()
        for i in range(100):
            arm0.send("arm1", [Message(Kind.CONSENSUS, "arm0", "arm1", "h_con", np.zeros((1, 2), np.float32), step=i)])
        first = arm1.recv(2.0)
        assert time.monotonic() - sent >= 0.045  # nothing arrives before the delay
        got = [first, *_recv_all(arm1, 0.5)]
        assert len(got) == arm0.counts["link_delayed"] == 100 - arm0.counts["link_dropped"]
        assert 30 <= len(got) <= 70  # drop:0.5 of 100 (a 99.9% interval is about 34-66)
        arm0.start_episode(7)  # the same episode seed draws the same drops
        before = arm0.counts["link_dropped"]
        for i in range(100):
            arm0.send("arm1", [Message(Kind.CONSENSUS, "arm0", "arm1", "h_con", np.zeros((1, 2), np.float32), step=i)])
        assert arm0.counts["link_dropped"] - before == 100 - len(got)
        _recv_all(arm1, 0.3)
    finally:
        arm0.close()
        arm1.close()


def test_fault_specs_parse_and_bad_ones_are_clear_errors():
    chain = [[0, 1], [1, 2]]
    agents = ["arm0", "arm1", "arm2"]
    links = parse_links("arm1-arm0=delay:50ms,drop:0.3; arm1-arm2=delay:0.2s", agents, chain)
    assert links == {("arm0", "arm1"): LinkFault(0.05, 0.3), ("arm1", "arm2"): LinkFault(0.2, 0.0)}
    assert parse_process_faults(["arm1@step=20"], ["arm0@step=3"], agents) == [ProcessFault("arm0", 3, True), ProcessFault("arm1", 20)]
    for spec, match in (("arm0-arm2=drop:0.1", "not neighbours"), ("arm0-arm9=drop:0.1", "unknown agent 'arm9'"),
                        ("arm0-arm1=delay:50", "with a unit"), ("arm0-arm1=drop:2", r"in \[0, 1\]"), ("arm0-arm1=melt:1", "unknown fault"),
                        ("arm0=drop:0.1", "not of the form"), ("arm0-arm1=drop:0.1;arm1-arm0=delay:1ms", "given twice")):
        with pytest.raises(ValueError, match=match):
            parse_links(spec, agents, chain)
    for kills, match in ((["arm1"], "AGENT@step=T"), (["arm7@step=2"], "unknown agent 'arm7'"), (["arm1@step=2", "arm1@step=3"], "more than one")):
        with pytest.raises(ValueError, match=match):
            parse_process_faults(kills, [], agents)


# ---------------------------------------------------------------- agent folders


@pytest.fixture(scope="module")
def run3(tmp_path_factory) -> Path:
    """3 agents on a chain (the middle one talks to both ends), orthogonal restriction maps."""
    return tiny_run(tmp_path_factory.mktemp("run3"), "transport_n", {"n_arms": 3, "max_steps": 8}, edges=[[0, 1], [1, 2]],
                    restriction_maps="orthogonal")


def test_each_agent_folder_holds_its_own_networks_only(run3, tmp_path):
    """3 agents on a chain with orthogonal maps: a folder's keys are its own modules, the maps of its
    own edges, its normaliser statistics; the folders together hold each network exactly once."""
    from safetensors.torch import load_file

    from sheafpolicy.deploy.artifacts import load_agent, read_deployment
    from sheafpolicy.deploy.export import export_agents
    from sheafpolicy.train.build import load_policy

    run = run3
    folders = export_agents(run, tmp_path / "export")
    policy, _ = load_policy(run)
    assert read_deployment(tmp_path / "export")["agents"] == ["arm0", "arm1", "arm2"]
    per_member = sum(p.numel() for m in (policy.ego_encoders, policy.con_encoders, policy.heads) for p in m.parameters())
    exported = 0
    for i, folder in enumerate(folders):
        weights = load_file(folder / "weights.safetensors")
        groups = {k.split(".")[0] for k in weights}
        assert groups == {"normalizer", "ego_encoder", "con_encoder", "head", "tom", "confidence_trunk", "confidence_head", "sheaf"}
        assert {k.split(".")[1].split("/")[0] for k in weights if k.startswith("normalizer.") and k != "normalizer.fitted"} == {f"arm{i}"}
        neighbours = policy.graph.neighbors(i)
        assert {k.split(".")[1] for k in weights if k.startswith("tom.")} == {str(v) for v in neighbours}
        assert weights["sheaf.maps.fixed"].shape[:2] == (2, len(neighbours))  # F_u, F_v of its own edges only
        exported += sum(v.numel() for k, v in weights.items() if k.split(".")[0] in ("ego_encoder", "con_encoder", "head"))
        agent, spec = load_agent(folder)
        assert spec["neighbours"] == [f"arm{v}" for v in neighbours] and spec["sl"]["rounds"] == policy.cfg.sl_steps
        assert set(spec["stalks"]["con"]) == {f"arm{v}" for v in [i, *neighbours]}
        assert set(spec["stalks"]["edges"]) == {f"arm{min(i, v)}-arm{max(i, v)}" for v in neighbours}
        original = policy.agent(i).state_dict()
        assert all(torch.equal(t, original[k]) for k, t in agent.state_dict().items())
    assert exported == per_member  # each agent's encoders and head once, nobody else's
    (folders[1] / "weights.safetensors").write_bytes(b"x" + (folders[1] / "weights.safetensors").read_bytes()[1:])
    with pytest.raises(ValueError, match="corrupted or changed"):
        load_agent(folders[1])


def test_a_latenttom_run_exported_with_sl_is_the_latenttom_sl_export(export2, tmp_path):
    """The two methods train identically (tiny_run seeds both), so --sl gives the latenttom_sl agents."""
    from safetensors.torch import load_file

    from sheafpolicy.cli import main
    from sheafpolicy.deploy.artifacts import load_agent, read_deployment

    run = tiny_run(tmp_path / "latenttom", "pusht2", {"max_steps": 12}, method="latenttom")
    assert main(["export", "--ckpt", str(run), "--out", str(tmp_path / "plain")]) == 0
    assert main(["export", "--ckpt", str(run), "--out", str(tmp_path / "sl"), "--sl"]) == 0
    assert read_deployment(tmp_path / "sl")["method"] == "latenttom_sl" == read_deployment(export2)["method"]
    assert read_deployment(tmp_path / "sl")["source"]["consensus_at_inference"] is True
    for agent in AGENTS2:
        assert load_agent(tmp_path / "plain" / agent)[1]["sl"]["rounds"] == 0
        assert load_agent(tmp_path / "sl" / agent)[1]["sl"] == load_agent(export2 / agent)[1]["sl"]
        ours, theirs = (load_file(d / agent / "weights.safetensors") for d in (tmp_path / "sl", export2))
        assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    # --sl-eta: another SL step without retraining; "auto" is resolved to the whole sheaf's number
    from sheafpolicy.train.build import load_policy

    stable = load_policy(run, consensus_at_inference=True, sl_eta="auto")[0].consensus_eta()
    for eta, expected in (("0.05", 0.05), ("auto", stable)):
        assert main(["export", "--ckpt", str(run), "--out", str(tmp_path / eta), "--sl", "--sl-eta", eta]) == 0
        assert read_deployment(tmp_path / eta)["source"]["sl_eta"] == (float(eta) if eta != "auto" else eta)
        assert {load_agent(tmp_path / eta / agent)[1]["sl"]["eta"] for agent in AGENTS2} == {expected}
    assert 0 < stable < 1  # two agents, identity maps: lambda_max = 2, so a stable step is below 2 / 2


def test_export_and_agent_commands_refuse_bad_input_with_one_line(run2, export2, tmp_path, capsys):
    from sheafpolicy.cli import main

    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("mine")
    assert main(["export", "--ckpt", str(run2), "--out", str(tmp_path / "taken")]) == 2
    assert "is not empty and holds no export" in capsys.readouterr().err
    assert main(["export", "--ckpt", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2
    assert "no checkpoint in" in capsys.readouterr().err
    agent = ["agent", "--dir", str(export2 / "arm0"), "--listen", "tcp://127.0.0.1:1"]
    assert main([*agent, "--connect", "sim=tcp://127.0.0.1:2", "--connect", "arm5=tcp://127.0.0.1:3"]) == 2
    err = capsys.readouterr().err
    assert "arm5 is neither the simulator ('sim') nor a graph neighbour (neighbours: arm1)" in err and err.count("\n") == 1
    assert main([*agent, "--connect", "sim=tcp://127.0.0.1:2"]) == 2
    assert "--connect lacks arm1" in capsys.readouterr().err
    assert main(["agent", "--dir", str(tmp_path), "--listen", "tcp://127.0.0.1:1"]) == 2
    assert "is not an agent folder: no agent.json" in capsys.readouterr().err
    assert main(["deploy", "--dir", str(export2), "--task", "pour2", "--episodes", "1"]) == 2
    assert "holds a policy exported for 'pusht2'" in capsys.readouterr().err
    assert main(["deploy", "--dir", str(export2), "--task", "pusht2", "--link", "arm0-arm1=drop:7"]) == 2
    assert "P must lie in [0, 1]" in capsys.readouterr().err


class _Inbox(Transport):
    """An in-memory Transport: what the runtime sends is recorded, nothing arrives."""

    def __init__(self, name, accept):
        super().__init__(name, accept)
        self.sent = []

    def send(self, receiver, packet):
        self.sent.append((receiver, packet))
        return True

    def recv(self, timeout):
        return None

    def wait_connected(self, receiver, timeout):
        return True

    def close(self):
        """Nothing to release: no sockets."""


def test_the_runtime_drops_consensus_messages_of_the_wrong_shape_dtype_or_sender(export2):
    from sheafpolicy.deploy.artifacts import load_agent
    from sheafpolicy.deploy.runtime import AgentRuntime

    agent, spec = load_agent(export2 / "arm0")
    inbox = _Inbox("arm0", ["sim", "arm1"])
    runtime = AgentRuntime(agent, spec, inbox, round_deadline=0.01)
    runtime._reset(5)
    d = spec["stalks"]["con"]["arm1"]
    for sender, array in (("arm1", np.ones((1, d + 1), np.float32)), ("arm1", np.ones((1, d), np.float64)),
                          ("sim", np.ones((1, d), np.float32)), ("arm1", np.ones((1, d), np.float32))):
        runtime._handle([Message(Kind.CONSENSUS, sender, "arm0", "h_con", array, episode=5, step=0, round=0)], planning=False)
    assert inbox.counts["bad_shape"] == 2 and inbox.counts["not_neighbour"] == 1
    assert list(runtime.received["arm1"]) == [(5, 0, 0)]
    obs = [Message(Kind.OBSERVATION, "sim", "arm0", "ego/eef", np.zeros(2, np.float32), episode=5, step=0)]
    runtime._handle(obs, planning=False)  # con/state missing: refused
    assert inbox.counts["bad_shape"] == 3 and not inbox.sent


# ---------------------------------------------------------------- one process per agent on loopback


def _gone(pids: list[int], timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        alive = []
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 0)
                alive.append(pid)
        if not alive:
            return True
        time.sleep(0.05)
    return False


def _eval_actions(run: Path, seeds: list[int], policy_wrapper=None, faults=None):
    """Executed actions ``[T, N, A]`` per episode of the in-process evaluator, and its rows."""
    from sheafpolicy.evaluate.loading import load_run
    from sheafpolicy.evaluate.rollout import run_episode

    policy, env, _ = load_run(run)
    steps = []
    step = env.step
    env.step = lambda actions: (steps.append(np.stack([actions[a] for a in env.possible_agents])), step(actions))[1]
    out = []
    for seed in seeds:
        steps.clear()
        row, _ = run_episode(env, policy_wrapper(policy) if policy_wrapper else policy, seed, policy.cfg.n_obs_steps,
                             policy.cfg.n_action_steps, faults=faults)
        out.append((row, np.stack(steps)))
    return out


def _assert_same(deployed, evaluated):
    for row, actions, (eval_row, eval_actions) in zip(deployed.rows, deployed.actions, evaluated):
        assert actions.shape == eval_actions.shape
        assert np.abs(actions - eval_actions).max() <= 1e-5
        assert row["outcome"] == eval_row["outcome"] and row["steps"] == eval_row["steps"]
        assert row["pos_err"] == pytest.approx(eval_row["pos_err"], abs=1e-5)


def test_deploy_reproduces_eval_at_2_agents(run2, export2, tmp_path, capsys):
    """No faults, the same seeds, a generous deadline: deploy's actions and outcomes are eval's."""
    import csv

    from sheafpolicy.cli import main
    from sheafpolicy.deploy.deployment import run_deployment

    result = run_deployment(export2, 2, round_deadline=10.0, action_deadline=30.0, progress=False)
    _assert_same(result, _eval_actions(run2, [100_000, 100_001]))
    assert _gone(result.pids) and len(result.pids) == 2
    assert len(result.logs) == 2 * 6 and not any(log.missing for log in result.logs)
    counts = result.counts
    assert all(counts[a][c] == 0 for a in AGENTS2 for c in ("not_neighbour", "bad_shape", "malformed", "undeliverable"))
    assert counts["arm0"]["sent_packets"] == 2 * 6 * (3 + 1) + 1  # per plan 3 rounds to arm1 + 1 chunk; its hello
    # the commands: same episodes.csv as eval (the faults column too)
    assert main(["deploy", "--dir", str(export2), "--task", "pusht2", "--episodes", "1", "--round-deadline-ms", "10000",
                 "--out", str(tmp_path / "deployed")]) == 0
    assert main(["eval", "--ckpt", str(run2), "--episodes", "1", "--workers", "1", "--out", str(tmp_path / "evaluated")]) == 0
    assert "control step:        p50" in capsys.readouterr().out
    read = lambda p: list(csv.DictReader(open(p)))  # noqa: E731
    deployed, evaluated = read(tmp_path / "deployed" / "episodes.csv"), read(tmp_path / "evaluated" / "episodes.csv")
    assert [r.keys() for r in deployed] == [r.keys() for r in evaluated]
    assert [(r["seed"], r["outcome"], r["steps"], r["faults"]) for r in deployed] == [
        (r["seed"], r["outcome"], r["steps"], r["faults"]) for r in evaluated]
    import json

    summary = json.loads((tmp_path / "deployed" / "summary.json").read_text())
    assert summary["deploy"]["planning_steps"] == 6 and summary["deploy"]["latency_p50_ms"] > 0
    # every byte sent over 12 steps, 108-byte headers: the simulator's observations (ego/eef [4], con/state [12] to each
    # agent) and 2 stops; each agent's 6 chunks (action [2, 2] f32, timing [4] f64, traffic [2] i64), 6 x 3 consensus
    # messages ([1, 4] f32) and its hello
    observations, chunk, consensus = 2 * (2 * 108 + 4 * (4 + 12)), 3 * 108 + 16 + 32 + 16, 108 + 16
    assert summary["deploy"]["bytes_per_control_step"] == (12 * observations + 2 * 108 + 2 * (6 * chunk + 18 * consensus + 108)) / 12


def test_deploy_reproduces_eval_at_3_agents(run3, tmp_path):
    """A chain of 3 (the middle one talks to both ends), orthogonal restriction maps."""
    from sheafpolicy.deploy.deployment import run_deployment
    from sheafpolicy.deploy.export import export_agents

    export_agents(run3, tmp_path / "export")
    result = run_deployment(tmp_path / "export", 2, round_deadline=10.0, action_deadline=30.0, progress=False)
    _assert_same(result, _eval_actions(run3, [100_000, 100_001]))
    assert _gone(result.pids)
    assert result.counts["arm1"]["sent_packets"] == 2 * 4 * (3 * 2 + 1) + 1  # per plan 3 rounds to 2 neighbours + 1 chunk; hello


class _DropAfter:
    """The in-process policy as the deployment sees a kill at ``step``: from then on nothing of ``agent``'s
    arrives (each receiver keeps its last message) -- the reference for the killed-agent test."""

    def __init__(self, policy, agent: int, step: int):
        self.policy, self.agent, self.step, self.cfg, self.calls = policy, agent, step, policy.cfg, 0

    def reset(self):
        self.policy.reset()

    def predict_action(self, obs, **kwargs):
        t = self.calls * self.cfg.n_action_steps
        self.calls += 1
        hook = lambda r, msgs: {k: m for k, m in msgs.items() if t < self.step or k[0] != self.agent}  # noqa: E731
        return self.policy.predict_action(obs, message_hook=hook, **kwargs)


def test_a_killed_agent_holds_its_arm_while_the_others_carry_on_with_its_last_message(run2, export2):
    """--kill arm1@step=4: its arm holds from step 4 on, arm0 acts on arm1's last message, the
    episode completes; arm0's actions are those of the in-process policy that stops hearing from arm1."""
    from sheafpolicy.deploy.deployment import run_deployment
    from sheafpolicy.evaluate.faults import parse_faults

    result = run_deployment(export2, 1, process_faults=[ProcessFault("arm1", 4)], round_deadline=0.05, action_deadline=1.0,
                            progress=False)
    (row,), (actions,) = result.rows, result.actions
    assert row["steps"] == 12 and row["faults"] == "kill:arm1@step=4"
    assert np.all(actions[4:, 1] == 0) and np.abs(actions[:4, 1]).max() > 0  # held still (pusht2: zero displacement)
    assert np.abs(actions[4:, 0]).max() > 0
    assert [log.missing for log in result.logs] == [(), (), ("arm1",), (), (), ()]  # noticed once, then not waited for
    assert all("arm1" in log.absent for log in result.logs[2:])
    (_, reference), = _eval_actions(run2, [100_000], lambda p: _DropAfter(p, 1, 4), parse_faults("arm1=freeze:4:100", AGENTS2))
    assert np.abs(actions - reference).max() <= 1e-5
    assert _gone(result.pids) and set(result.counts) == {"arm0", "sim"}  # arm1 was dead at the end


def test_link_faults_act_in_the_agents_transports(export2):
    """--link arm0-arm1=delay:50ms,drop:0.3 with a 20 ms round deadline: every message is late or lost,
    each agent acts on the last one that arrived, and the episodes complete."""
    from sheafpolicy.deploy.deployment import run_deployment

    clean = run_deployment(export2, 1, round_deadline=1.0, progress=False)
    faulty = run_deployment(export2, 1, links="arm0-arm1=delay:50ms,drop:0.3", round_deadline=0.02, progress=False)
    assert faulty.rows[0]["steps"] == 12 and faulty.rows[0]["faults"] == "link:arm0-arm1=delay:50ms,drop:0.3"
    for a in AGENTS2:
        c = faulty.counts[a]
        assert c["link_dropped"] + c["link_delayed"] == 6 * 3 and c["link_dropped"] > 0 and c["link_delayed"] > 0
    assert np.abs(faulty.actions[0] - clean.actions[0]).max() > 1e-4  # the lost messages changed the consensus
    assert all(log.timings["arm0"][1] >= 3 * 0.02 for log in faulty.logs)  # every round waited out its deadline
    assert _gone(clean.pids + faulty.pids)


def test_a_restarted_agent_rejoins_at_the_next_control_step(export2):
    """--restart arm1@step=2 at 8 Hz: a fresh process comes up, plans at once for the step it first
    sees, and is back in the common schedule; the episode completes."""
    from sheafpolicy.deploy.deployment import run_deployment
    from sheafpolicy.envs import make

    env = make("pusht2", max_steps=32)
    result = run_deployment(export2, 1, env=env, process_faults=[ProcessFault("arm1", 2, restart=True)], round_deadline=0.05,
                            action_deadline=1.0, rate=8.0, progress=False)
    (row,), (actions,) = result.rows, result.actions
    assert row["steps"] == 32 and len(result.pids) == 3  # arm0, arm1, arm1 again
    absent = [log.step for log in result.logs if "arm1" in log.absent]
    assert absent and absent[0] == 2 and absent[-1] < 28  # gone at step 2, back before the end
    back = absent[-1] + 2
    assert np.abs(actions[back:, 1]).max() > 0  # it acts again
    assert "arm1" in result.logs[-1].timings  # and answers planning steps again (the last one at least)
    assert result.counts["arm1"]["sent_packets"] > 0
    assert _gone(result.pids)
    env.close()


@pytest.mark.slow
def test_exec_launched_agents_are_real_programs_that_need_no_env(run2, export2, tmp_path):
    """`python -m sheafpolicy agent` processes give eval's actions too, and loading an agent folder
    imports no env, dataset or zarr."""
    import subprocess
    import sys

    from sheafpolicy.deploy.deployment import run_deployment

    code = ("import sys; from sheafpolicy.deploy.agent_cli import main; from sheafpolicy.deploy.artifacts import load_agent; "
            f"load_agent({str(export2 / 'arm0')!r}); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('zarr', 'mujoco', 'robosuite', 'pettingzoo', 'gymnasium') "
            "or m.startswith(('sheafpolicy.envs', 'sheafpolicy.data.replay', 'sheafpolicy.data.sequence', 'sheafpolicy.train'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    assert out.strip() == "[]"
    result = run_deployment(export2, 1, round_deadline=10.0, action_deadline=60.0, launch="exec", progress=False)
    _assert_same(result, _eval_actions(run2, [100_000]))
    assert _gone(result.pids)

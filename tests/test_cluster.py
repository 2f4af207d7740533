"""`reproduce --backend ray` on a local Ray with 2 CPUs (~40 s: Ray's start and its workers' imports),
and the resources its tasks declare (a stand-in for Ray records them).

The local-Ray test is skipped when Ray is not installed (`pip install 'sheafpolicy[cluster]'`;
`make test` installs it).
"""

from __future__ import annotations

import itertools
import json
import os
import shutil

import pytest

from sheafpolicy.evaluate import cluster
from sheafpolicy.evaluate.jobs import Evaluation, RunJob
from sheafpolicy.evaluate.reproduce import main as reproduce_main

TINY = ["--task", "pusht2", "--methods", "nddp", "latenttom", "--seeds", "1", "--episodes", "2", "--collect-episodes", "3",
        "--steps", "2", "--workers", "1", "--env-option", "max_steps=4", "batch_size=4", "policy.down_dims=8,16",
        "policy.num_inference_steps=2", "progress=false"]


def _results(out) -> dict:
    """results.json's numbers, without the training times (the only values that differ between runs)."""
    results = json.loads((out / "results.json").read_text())["results"]
    for seeds in results.values():
        for entry in seeds.values():
            entry.pop("train_seconds")
    return results


@pytest.mark.slow
def test_reproduce_on_ray_equals_the_local_backend_and_each_resumes_the_other(tmp_path):
    ray = pytest.importorskip("ray")
    out = tmp_path / "rep"
    assert reproduce_main(["--out", str(out), *TINY]) == 0
    local = _results(out)
    out.rename(tmp_path / "local")
    # The Ray run starts from the local run's dataset and its nddp training (without its evaluations):
    # it must reuse that training, train latenttom, and evaluate both. Same path, so the same checkpoint bytes.
    out.mkdir()
    shutil.copytree(tmp_path / "local" / "dataset.zarr", out / "dataset.zarr")
    shutil.copytree(tmp_path / "local" / "nddp", out / "nddp", ignore=shutil.ignore_patterns("eval"))
    nddp_checkpoint = out / "nddp" / "seed_0" / "checkpoints" / "step_00000002" / "manifest.json"
    stamp = nddp_checkpoint.stat().st_mtime_ns
    ray.init(num_cpus=2, log_to_driver=False)
    try:
        assert reproduce_main(["--out", str(out), "--backend", "ray", *TINY]) == 0
    finally:
        ray.shutdown()
    assert nddp_checkpoint.stat().st_mtime_ns == stamp  # the local training was resumed, not redone
    assert (out / "latenttom" / "seed_0" / "checkpoints" / "step_00000002").is_dir()
    assert _results(out) == local  # every metric and the checkpoints' SHA-256: Ray's trainings are the local ones
    assert "--backend ray" in json.loads((out / "results.json").read_text())["command"]

    # and the local backend resumes what Ray wrote: nothing is trained or evaluated again
    latenttom_checkpoint = out / "latenttom" / "seed_0" / "checkpoints" / "step_00000002" / "manifest.json"
    summary = out / "latenttom" / "seed_0" / "eval" / "nominal" / "summary.json"
    stamps = latenttom_checkpoint.stat().st_mtime_ns, summary.stat().st_mtime_ns
    assert reproduce_main(["--out", str(out), *TINY]) == 0
    assert (latenttom_checkpoint.stat().st_mtime_ns, summary.stat().st_mtime_ns) == stamps
    assert _results(out) == local


def test_ray_backend_flags_are_checked(capsys):
    assert reproduce_main([*TINY, "--address", "auto"]) == 2
    assert "--address needs --backend ray" in capsys.readouterr().err


class FakeRay:
    """What run_on_ray asks of Ray, recorded: each task's options; tasks return None without running."""

    def __init__(self, gpus: int, initialized: bool = True):
        self.gpus, self.tasks, self.ids = gpus, [], itertools.count()
        self.initialized, self.calls = initialized, []

    def is_initialized(self) -> bool:
        return self.initialized

    def init(self, **kwargs) -> None:
        self.calls.append(("init", kwargs))

    def shutdown(self) -> None:
        self.calls.append(("shutdown", {}))

    def cluster_resources(self) -> dict:
        return {"CPU": 16, **({"GPU": self.gpus} if self.gpus else {})}

    def remote(self, fn):
        fake = self

        class Task:
            def options(self, **options):
                return type("Bound", (), {"remote": lambda _, *args: fake.submit(fn, options)})()

        return Task()

    def submit(self, fn, options: dict) -> int:
        self.tasks.append((fn.__name__, options))
        return next(self.ids)

    def wait(self, waiting: list, num_returns: int):
        return waiting[:num_returns], waiting[num_returns:]

    def get(self, ref):
        return None


@pytest.mark.parametrize("gpus", [0, 2])
def test_ray_tasks_declare_their_cpus_and_gpus(monkeypatch, gpus):
    fake = FakeRay(gpus)
    monkeypatch.setattr(cluster, "_import_ray", lambda: fake)
    config = {"device": "auto", "torch_threads": 3}
    evaluations = (Evaluation("nominal", 4, workers=2), Evaluation("drop_0.5", 4, workers=1, faults="arm0=drop:0.5"))
    jobs = [RunJob(m, 0, f"runs/{m}", config, evaluations) for m in ("nddp", "latenttom")]
    done = cluster.run_on_ray(jobs, address="auto")
    assert set(done) == {("nddp", 0), ("latenttom", 0)}
    options = [(name, o["num_cpus"], o["num_gpus"], o["max_retries"]) for name, o in fake.tasks]
    train, evaluate = ("run_training", 3, min(gpus, 1), cluster.RETRIES), "_evaluate_after_training"
    share = cluster.EVALUATION_GPU_SHARE if gpus else 0
    assert options == 2 * [train, (evaluate, 2, share, cluster.RETRIES), (evaluate, 1, share, cluster.RETRIES)]


def test_jobs_that_share_a_run_share_its_one_training_task(monkeypatch):
    fake = FakeRay(0)
    monkeypatch.setattr(cluster, "_import_ray", lambda: fake)
    config, evaluations = {"device": "cpu", "torch_threads": 1}, (Evaluation("nominal", 4, workers=1),)
    jobs = [RunJob("latenttom", 0, "runs/latenttom/seed_0", config, evaluations),
            RunJob("latenttom_sl", 0, "runs/latenttom/seed_0", config, evaluations,
                   eval_dir="runs/latenttom_sl/seed_0/eval", consensus_at_inference=True)]
    done = cluster.run_on_ray(jobs, address="auto")
    assert [name for name, _ in fake.tasks] == ["run_training", "_evaluate_after_training", "_evaluate_after_training"]
    assert set(done) == {("latenttom", 0), ("latenttom_sl", 0)}
    assert all(set(entry["eval"]) == {"nominal"} for entry in done.values())


@pytest.mark.parametrize(("address", "init"), [(None, {"num_cpus": os.cpu_count()}), ("auto", {"address": "auto"}),
                                               ("10.0.0.1:6379", {"address": "10.0.0.1:6379"})])
def test_ray_starts_locally_with_the_machines_cores_or_joins_the_address(monkeypatch, address, init):
    fake = FakeRay(0, initialized=False)
    monkeypatch.setattr(cluster, "_import_ray", lambda: fake)
    assert cluster.run_on_ray([], address=address) == {}
    assert fake.calls == [("init", {**init, "log_to_driver": True}), ("shutdown", {})]  # and leaves what it started


@pytest.mark.parametrize(("device", "gpus", "message"), [
    ("cuda:1", 2, "every task gets its own GPU; pass --device cuda"),
    ("cuda", 0, "the Ray cluster has no GPU"),
    ("mps", 0, "Ray does not schedule Apple GPUs"),
])
def test_ray_refuses_devices_it_cannot_schedule(monkeypatch, device, gpus, message):
    monkeypatch.setattr(cluster, "_import_ray", lambda: FakeRay(gpus))
    job = RunJob("nddp", 0, "runs/nddp", {"device": device, "torch_threads": 1}, ())
    with pytest.raises(ValueError, match=message):
        cluster.run_on_ray([job], address="auto")

"""``reproduce --backend ray``: the protocol's trainings and evaluations as Ray tasks (docs/cluster.md).

    sheafpolicy reproduce --task pusht2 --backend ray                  # a local Ray with this machine's cores
    sheafpolicy reproduce --task pusht2 --backend ray --address auto   # the cluster this node joined (`ray start`)

Each (method, seed) training is one task (:func:`~sheafpolicy.evaluate.jobs.run_training`); each
evaluation of it is one task (:func:`~sheafpolicy.evaluate.jobs.run_evaluation`) that Ray starts once
the training has finished; jobs that share a run directory (``latenttom_sl`` on the
``latenttom`` run) share its one training task. Resources: a training asks for ``torch_threads`` CPUs, plus one GPU when
the runs compute on a GPU (``--device cuda``, or ``auto`` on a cluster that has GPUs; Ray's
``CUDA_VISIBLE_DEVICES`` makes it the task's ``cuda:0``); an evaluation asks for its ``workers``
CPUs (the simulator runs on CPUs) and, on a GPU, a quarter of one. The tasks are the local
backend's functions on the same run directories, so the files are the same whichever backend
wrote them, and a rerun with either resumes the other's. A task whose worker or node
dies is retried (up to :data:`RETRIES` times): a training resumes from the run's newest
checkpoint, an evaluation starts over. Errors in a task (bad input) are raised here as raised there.
"""

from __future__ import annotations

import os
from typing import Any

from tqdm.auto import tqdm

from sheafpolicy.evaluate.jobs import Evaluation, RunJob, run_evaluation, run_training

__all__ = ["EVALUATION_GPU_SHARE", "RETRIES", "run_on_ray"]

#: how often Ray reruns a task whose worker process or node died (not on an error raised by the task).
RETRIES = 3
#: the GPU fraction an evaluation task asks for when the runs compute on GPUs (4 share one).
EVALUATION_GPU_SHARE = 0.25


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray: pip install 'sheafpolicy[cluster]'") from None
    return ray


def _evaluate_after_training(train_seconds: float | None, job: RunJob, evaluation: Evaluation) -> dict:
    """An evaluation task: Ray passes the finished training's result, so it starts after it."""
    return run_evaluation(job, evaluation)


def _gpus_per_training(ray: Any, device: str) -> int:
    """1 when the runs compute on a GPU, else 0; refuses a GPU device on a cluster without GPUs."""
    gpus = ray.cluster_resources().get("GPU", 0)
    if device.startswith("cuda:"):
        raise ValueError(f"--device {device} with --backend ray: every task gets its own GPU; pass --device cuda")
    if device == "cuda" and gpus == 0:
        raise ValueError("--device cuda: the Ray cluster has no GPU; pass --device cpu or --device auto")
    if device == "mps":
        raise ValueError("--device mps with --backend ray: Ray does not schedule Apple GPUs; pass --device cpu")
    return 1 if device == "cuda" or (device == "auto" and gpus > 0) else 0


def run_on_ray(jobs: list[RunJob], address: str | None = None) -> dict[tuple[str, int], dict[str, Any]]:
    """The Ray backend: ``run_training(job)`` and ``run_evaluation(job, evaluation)`` of every job as Ray tasks.

    address: ``None`` starts a local Ray with ``os.cpu_count()`` CPUs; ``"auto"`` or ``"HOST:PORT"``
    joins a running cluster. Returns ``{(method, seed): {"train_seconds": ..., "eval": {name: summary}}}``
    like :func:`~sheafpolicy.evaluate.jobs.run_locally`.
    """
    ray = _import_ray()
    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=os.cpu_count(), log_to_driver=True)
        else:
            ray.init(address=address, log_to_driver=True)
    try:
        gpus = _gpus_per_training(ray, jobs[0].config["device"]) if jobs else 0
        train_task, evaluate_task = ray.remote(run_training), ray.remote(_evaluate_after_training)
        tasks: dict[Any, list[tuple[RunJob, str | None]]] = {}  # a training shared by jobs serves each of them
        trainings: dict[str, Any] = {}  # run directory -> its training task: one per run, however many jobs share it
        for job in jobs:
            trained = trainings.get(job.run_dir)
            if trained is None:
                trained = trainings[job.run_dir] = train_task.options(
                    num_cpus=job.config["torch_threads"], num_gpus=gpus, max_retries=RETRIES,
                    name=f"train {job.method} seed {job.seed}",
                ).remote(job)
            tasks.setdefault(trained, []).append((job, None))
            for evaluation in job.evaluations:
                evaluated = evaluate_task.options(
                    num_cpus=evaluation.workers, num_gpus=EVALUATION_GPU_SHARE if gpus else 0, max_retries=RETRIES,
                    name=f"evaluate {job.method} seed {job.seed} {evaluation.name}",
                ).remote(trained, job, evaluation)
                tasks[evaluated] = [(job, evaluation.name)]
        done = {(job.method, job.seed): {"train_seconds": None, "eval": {e.name: None for e in job.evaluations}}
                for job in jobs}
        with tqdm(total=len(tasks), desc="ray tasks", unit="task") as bar:
            waiting = list(tasks)
            while waiting:
                (ready,), waiting = ray.wait(waiting, num_returns=1)
                try:
                    value = ray.get(ready)
                except ray.exceptions.RayTaskError as exc:  # the task's own exception, as the local backend raises it
                    raise (exc.cause if isinstance(exc.cause, BaseException) else exc) from None
                for job, name in tasks[ready]:
                    entry = done[job.method, job.seed]
                    if name is None:
                        entry["train_seconds"] = value
                        bar.write(f"== {job.method} seed {job.seed}: trained -> {job.run_dir}")
                    else:
                        entry["eval"][name] = value
                        bar.write(f"   {job.method} seed {job.seed}: evaluated {name}")
                bar.update(1)
        return done
    finally:
        if started:
            ray.shutdown()

"""`reproduce --backend ray` on a local Ray with 2 CPUs (~40 s: Ray's start and its workers' imports).

Skipped when Ray is not installed (`pip install 'sheafpolicy[cluster]'`; `make test` installs it).
"""

from __future__ import annotations

import json
import shutil

import pytest

from sheafpolicy.evaluate.reproduce import main as reproduce_main

ray = pytest.importorskip("ray")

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

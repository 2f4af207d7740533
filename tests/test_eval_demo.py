"""`sheafpolicy demo --quick`: every phase runs, the report names its files, a rerun reuses the runs."""

from __future__ import annotations

import json

import pytest

from sheafpolicy.evaluate.demo import main as demo_main


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert demo_main(["--quick", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    for text in ("success rate", "nddp", "latenttom", str(out / "demo.png"), ".mp4", str(out / "consensus_pca.png"),
                 "successes, 95% interval [", "recipe mlp_h16_abs_demo"):
        assert text in printed
    assert (out / "demo.png").stat().st_size > 0
    assert list((out / "latenttom" / "eval" / "videos").glob("*.mp4"))
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["results"]) == {"nddp", "latenttom"}
    assert all(s["episodes"] == 2 for s in summary["results"].values())
    assert demo_main(["--quick", "--out", str(out), "--workers", "1"]) == 0
    assert "reusing the finished run" in capsys.readouterr().out
    assert demo_main(["--out", str(out)]) == 2  # a full-budget demo refuses the quick run's directory


def test_the_comparison_says_whether_the_intervals_tell_the_methods_apart():
    from sheafpolicy.evaluate.demo import _comparison

    apart = _comparison({"nddp": {"success_mean": 0.1, "episodes": 50}, "latenttom": {"success_mean": 0.9, "episodes": 50}})
    assert "nddp       5/50 successes, 95% interval [4%, 21%]" in apart
    assert "do not overlap: latenttom is ahead" in apart
    close = _comparison({"nddp": {"success_mean": 0.4, "episodes": 20}, "latenttom": {"success_mean": 0.5, "episodes": 20}})
    assert "The intervals overlap: these episodes cannot tell the two methods apart." in close

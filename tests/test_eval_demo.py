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
    for text in ("success rate", "nddp", "latenttom", str(out / "demo.png"), ".mp4", str(out / "consensus_pca.png")):
        assert text in printed
    assert (out / "demo.png").stat().st_size > 0
    assert list((out / "latenttom" / "eval" / "videos").glob("*.mp4"))
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["results"]) == {"nddp", "latenttom"}
    assert all(s["episodes"] == 2 for s in summary["results"].values())
    assert demo_main(["--quick", "--out", str(out), "--workers", "1"]) == 0
    assert "reusing the finished run" in capsys.readouterr().out
    assert demo_main(["--out", str(out)]) == 2  # a full-budget demo refuses the quick run's directory

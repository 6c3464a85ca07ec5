"""``plug-vla demo`` itself, end to end at a small size: record, train, evaluate, report.

One CLI run (4 expert episodes, the tiny backbone trained 2 steps, one held-out seed of 12 control
steps per actor), then its outputs are read back: the printed table against the summary json, the
records' end reasons, the plot as a PNG, the videos decoded frame by frame.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from plug_vla.cli.demo import EVAL_SEED0, LABELS
from tests.conftest import run_cli

EVAL_STEPS = 12  # the scripted expert succeeds on the held-out seed in 9; the 2-step policy cannot
REASONS = {"success", "wrong_object", "timeout", "env_done", "step_cap", "invalid_chunk", "safety_stop"}


def test_demo_runs_small_and_its_table_plot_videos_and_summary_agree(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = run_cli(
        "demo",
        "--out", str(out),
        "--episodes", "4",
        "--eval-episodes", "1",
        "--eval-steps", str(EVAL_STEPS),
        "--workers", "0",
        "backbone.preset=tiny",
        "trainer.max_steps=2",
        "data.batch_size=8",
        "trainer.enable_progress_bar=false",
        timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    summary = json.loads((out / "demo_summary.json").read_text())
    table = summary["table"]
    assert set(table) == set(LABELS) and all(row["n"] == 1 for row in table.values())
    assert summary["seeds"] == [EVAL_SEED0] and summary["success_rate"] == table["policy"]["success"]
    assert (Path(summary["policy_dir"]) / "manifest.json").is_file()
    assert table["expert"]["success"] == 1.0 and table["policy"]["success"] == 0.0  # rows tell apart
    info = json.loads((out / "dataset" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4

    # the printed table: one row per actor, with the json's episodes and success
    for actor, label in LABELS.items():
        m = re.search(rf"^{re.escape(label)}\s+(\d+)\s+([\d.]+)%$", r.stdout, re.M)
        assert m, f"no table row for {label!r} in:\n{r.stdout[-3000:]}"
        assert int(m.group(1)) == table[actor]["n"]
        assert float(m.group(2)) == round(100 * table[actor]["success"], 1)
    rate = re.search(r"SUCCESS RATE \(trained policy, 1 held-out episodes\): ([\d.]+)%", r.stdout)
    assert rate and float(rate.group(1)) == round(100 * summary["success_rate"], 1)

    # every record says why it ended, and the table's counts are those records'
    recs = {
        rec["actor"]: rec
        for rec in map(json.loads, map(Path.read_text, (out / "eval" / "episodes").glob("*.json")))
    }
    assert set(recs) == set(LABELS)
    for actor, rec in recs.items():
        assert rec["ended"] in REASONS and rec["steps"] <= EVAL_STEPS
        assert table[actor]["ended"] == {rec["ended"]: 1}
        assert rec["success"] == (rec["ended"] == "success")

    # the plot is a PNG matplotlib can read, at the size demo.plot draws (11 x 4 in at 110 dpi)
    png = out / "demo_plot.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    img = matplotlib.image.imread(png)
    assert img.shape[:2] == (440, 1210) and float(np.ptp(img[..., :3])) > 0  # drawn, not blank

    # the videos decode: the reset frame and one per step of that actor's episode
    import av

    for actor in ("policy", "expert"):
        with av.open(str(out / f"rollout_{actor}.mp4")) as f:
            frames = [fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)]
        assert len(frames) == recs[actor]["steps"] + 1 >= 2
        assert frames[0].ndim == 3 and frames[0].shape[2] == 3 and frames[0].std() > 0

"""Per-task and per-suite success rows from episode records (what ``plug-vla eval`` prints)."""

from __future__ import annotations

import json
from pathlib import Path

from plug_vla.evaluation.evaluate import EpisodeRecord, format_suite_table, save_records, suite_table


def _rec(actor: str, task: int, ok: bool, episode: int, suite: str = "libero_goal") -> EpisodeRecord:
    return EpisodeRecord(
        seed=episode,
        task=task,
        instruction=f"task {task}",
        actor=actor,
        success=ok,
        steps=10,
        time_to_success_s=1.0 if ok else None,
        wall_s=0.1,
        subtasks={"on(a, b)": ok},
        init_state=episode,
        suite=suite,
    )


def test_suite_rows_average_their_episodes(tmp_path: Path) -> None:
    recs = [_rec("expert", 1, e != 0, e) for e in range(4)] + [_rec("expert", 8, True, e) for e in range(4)]
    recs += [_rec("zero", t, False, e) for t in (1, 8) for e in range(4)]
    table = suite_table(recs)
    goal = table["expert"]["libero_goal"]
    assert goal["n"] == 8 and goal["success"] == 7 / 8
    assert goal["tasks"]["1"]["success"] == 0.75 and goal["tasks"]["8"]["success"] == 1.0
    assert goal["tasks"]["1"]["subtasks"] == {"on(a, b)": 0.75}
    assert table["zero"]["libero_goal"]["success"] == 0.0
    text = format_suite_table(table)
    assert "[1] task 1" in text and "87.5%" in text and "75.0%" in text
    save_records(recs, tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["suites"]["expert"]["libero_goal"]["n"] == 8
    assert len(list((tmp_path / "episodes").glob("*.json"))) == 16

"""``plug-vla report <rollout datasets...>``: deployment metrics from recorded rollouts, per checkpoint.

The second source document's table: success rate, progress score (per subtask where the task has
subtasks), intervention rate, cycle time and safety violations by kind. Inputs are LeRobot
datasets recorded by ``lerobot-rollout`` (frame counts from ``meta/``), plus the two logs the
plug_vla plugins write beside them (by default in ``<dataset>/plug_vla/``):

- ``episodes.jsonl`` (``--robot.log_dir``, the sim robot): one line per episode with success,
  subtasks reached, steps, why it ended, time to success. A real robot has no such oracle: those
  columns are then empty, the rest still counts.
- ``safety.jsonl`` (``--policy.safety_log``, the ``plug_vla_safety`` step): a ``session`` line
  naming the policy directory (the checkpoint rows are grouped by) and one line per intervention.

Definitions: progress = subtasks reached / subtasks of the task (a success counts as all
reached), averaged over episodes; intervention rate = actions the filter changed or rejected /
actions sent; cycle time = simulated seconds to success, over successful episodes.
"""

from __future__ import annotations

import json
import logging
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def _jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def episode_lengths(root: Path) -> list[int]:
    """Frames per episode from a LeRobot v3 dataset's ``meta/episodes`` parquet files."""
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    rows: list[tuple[int, int]] = []
    for f in files:
        t = pq.read_table(f, columns=["episode_index", "length"]).to_pydict()
        rows += list(zip(t["episode_index"], t["length"], strict=True))
    return [n for _, n in sorted(rows)]


def read_rollout(root: Path, logs: Path | None = None) -> dict[str, Any]:
    """One rollout dataset and its plug_vla logs -> per-episode rows."""
    root = Path(root)
    logs = Path(logs) if logs else root / "plug_vla"
    lengths = episode_lengths(root)
    outcomes = {int(r["episode"]): r for r in _jsonl(logs / "episodes.jsonl")}
    safety = _jsonl(logs / "safety.jsonl")
    session = next((r for r in safety if r.get("event") == "session"), {})
    by_ep: dict[int, Counter[str]] = defaultdict(Counter)
    for r in safety:
        if r.get("event") == "intervention":
            by_ep[int(r["episode"])][str(r["kind"])] += 1
    rows = []
    for i, n in enumerate(lengths):
        o = outcomes.get(i)
        rows.append(
            {
                "dataset": str(root),
                "episode": i,
                "frames": n,
                "steps": int(o["steps"]) if o else n,
                "success": bool(o["success"]) if o else None,
                "subtasks": dict(o.get("subtasks") or {}) if o else {},
                "ended": o.get("ended") if o else None,
                "time_to_success_s": o.get("time_to_success_s") if o else None,
                "seed": o.get("seed") if o else None,
                "instruction": o.get("instruction") if o else None,
                "interventions": dict(by_ep.get(i, Counter())),
            }
        )
    checkpoint = session.get("policy_dir") or "(unknown policy)"
    return {"dataset": str(root), "checkpoint": checkpoint, "episodes": rows}


def progress(row: dict[str, Any]) -> float | None:
    if row["success"] is None:
        return None
    if row["success"] or not row["subtasks"]:
        return 1.0 if row["success"] else 0.0
    return float(np.mean([bool(v) for v in row["subtasks"].values()]))


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-checkpoint metrics over its episodes (see the module docstring for the definitions)."""
    judged = [r for r in rows if r["success"] is not None]
    steps = sum(int(r["steps"]) for r in rows)
    kinds: Counter[str] = Counter()
    for r in rows:
        kinds.update(r["interventions"])
    subtasks = sorted({k for r in judged for k in r["subtasks"]})
    tts = [
        float(r["time_to_success_s"]) for r in judged if r["success"] and r["time_to_success_s"] is not None
    ]
    prog = [p for p in (progress(r) for r in rows) if p is not None]
    return {
        "episodes": len(rows),
        "judged": len(judged),
        "success_rate": float(np.mean([r["success"] for r in judged])) if judged else None,
        "progress": float(np.mean(prog)) if prog else None,
        "subtasks": {k: float(np.mean([bool(r["subtasks"].get(k)) for r in judged])) for k in subtasks},
        "actions": steps,
        "interventions": int(sum(kinds.values())),
        "intervention_rate": float(sum(kinds.values()) / steps) if steps else 0.0,
        "episodes_with_intervention": int(sum(1 for r in rows if r["interventions"])),
        "cycle_time_s": float(np.mean(tts)) if tts else None,
        "violations": dict(sorted(kinds.items())),
        "ended": dict(sorted(Counter(r["ended"] for r in rows if r["ended"]).items())),
    }


def build_report(datasets: list[Path], logs: list[Path] | None = None) -> dict[str, Any]:
    per: dict[str, list[dict[str, Any]]] = defaultdict(list)
    sources: dict[str, list[str]] = defaultdict(list)
    for i, root in enumerate(datasets):
        ro = read_rollout(root, logs[i] if logs and i < len(logs) else None)
        per[ro["checkpoint"]] += ro["episodes"]
        sources[ro["checkpoint"]].append(ro["dataset"])
    return {
        "checkpoints": {ck: {**summarize(rows), "datasets": sources[ck]} for ck, rows in per.items()},
        "episodes": [r for rows in per.values() for r in rows],
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def to_markdown(report: dict[str, Any]) -> str:
    lines = [
        "| checkpoint | episodes | success | progress | subtasks | intervention rate | cycle time (s) "
        "| safety violations |",
        "|---|---:|---:|---:|---|---:|---:|---|",
    ]
    for ck, s in report["checkpoints"].items():
        sub = ", ".join(f"{k} {_pct(v)}" for k, v in s["subtasks"].items()) or "-"
        viol = ", ".join(f"{k} {v}" for k, v in s["violations"].items()) or "none"
        ct = "-" if s["cycle_time_s"] is None else f"{s['cycle_time_s']:.2f}"
        rate = f"{100 * s['intervention_rate']:.2f}% ({s['interventions']}/{s['actions']})"
        lines.append(
            f"| `{ck}` | {s['episodes']} | {_pct(s['success_rate'])} | {_pct(s['progress'])} | {sub} "
            f"| {rate} | {ct} | {viol} |"
        )
    return "\n".join(lines) + "\n"


def plot(report: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cks = list(report["checkpoints"])
    labels = [Path(c).parent.name or c for c in cks]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    x = np.arange(len(cks))
    for j, (key, name) in enumerate((("success_rate", "success"), ("progress", "progress"))):
        vals = [report["checkpoints"][c][key] or 0.0 for c in cks]
        ax[0].bar(x + 0.4 * j, vals, 0.4, label=name)
    ax[0].set_xticks(x + 0.2, labels, rotation=15)
    ax[0].set_ylim(0, 1)
    ax[0].legend()
    ax[0].set_title("per checkpoint")
    kinds = sorted({k for c in cks for k in report["checkpoints"][c]["violations"]})
    for j, k in enumerate(kinds):
        ax[1].bar(
            x + j * 0.8 / max(len(kinds), 1),
            [report["checkpoints"][c]["violations"].get(k, 0) for c in cks],
            0.8 / max(len(kinds), 1),
            label=k,
        )
    ax[1].set_xticks(x, labels, rotation=15)
    ax[1].set_title("safety violations by kind")
    if kinds:
        ax[1].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(report: dict[str, Any], out: Path) -> dict[str, Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out / "report.md", "json": out / "report.json", "plot": out / "report.png"}
    paths["markdown"].write_text(to_markdown(report))
    paths["json"].write_text(json.dumps(report, indent=1))
    plot(report, paths["plot"])
    return paths


def cmd_report(args: Any) -> int:
    report = build_report(
        [Path(d) for d in args.datasets], [Path(p) for p in args.logs] if args.logs else None
    )
    paths = write_report(report, Path(args.out))
    print(to_markdown(report), end="")
    print("written: " + ", ".join(str(p) for p in paths.values()))
    return 0


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "report",
        help="deployment metrics from lerobot-rollout datasets: success, progress, interventions, cycle time",
        description=__doc__,
    )
    s.add_argument("datasets", nargs="+", help="LeRobot datasets recorded by lerobot-rollout")
    s.add_argument(
        "--logs",
        nargs="*",
        default=None,
        help="the plug_vla log folder of each dataset, in order (default: <dataset>/plug_vla)",
    )
    s.add_argument("--out", default="outputs/report", help="folder for report.md, report.json, report.png")
    s.set_defaults(fn=cmd_report)

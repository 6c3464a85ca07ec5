"""``plug-vla predict``: offline inference of a policy on frames of a LeRobot dataset.

The real-robot recipes have no simulator, and the second source document's roadmap asks for
exactly this step before any robot moves: "run offline inference on validation episodes and
compare predicted actions with ground truth". So by default predict reads the validation episodes
of the split the policy trained with (``data.val_fraction`` / ``data.split_seed`` of its recipe
through ``plug_vla.data.datamodule.split_episodes``, or the split a checkpoint's data module saved)
of the recipe's dataset. Frames are read with lerobot's own reader, encoded as in training (dataset
orientation, no simulator flip), the policy samples one chunk per frame, and both chunks are
decoded to raw actions in the dataset's layout. It reports the error per action dimension (named
as the dataset names them) and plots predicted against recorded trajectories. The error is
reported, never judged: a 2-step policy is plumbing, not quality.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def predict_frames(
    policy_dir: str | Path,
    root: str | Path | None = None,
    repo_id: str | None = None,
    frames: int = 32,
    episodes: list[int] | None = None,
    seed: int = 0,
    plot: str | Path | None = None,
    accel: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Sample one chunk at each of ``frames`` evenly spaced frames (<= 0: every frame) of
    ``episodes`` (default: the training split's validation episodes); returns chunks and errors.

    ``policy_dir``: a policy directory, a training checkpoint or a run directory
    (``plug_vla.compose.load``). ``root``: default the dataset the policy's recipe trained on.
    ``plot``: a PNG path for the predicted-vs-recorded trajectories (None: no plot).
    ``accel``: overrides of the recipe's ``accel:`` section (``plug_vla.accel.config``)."""
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.accel.config import accel_config
    from plug_vla.accel.generic import accelerate
    from plug_vla.compose.load import load_policy, resolve_policy_path
    from plug_vla.core.contracts import ActionChunk
    from plug_vla.data.datamodule import FrameSource

    accel_config(None, accel)  # a bad accel key fails before the model loads
    source = resolve_policy_path(policy_dir)
    policy = load_policy(source)
    accelerate(policy, accel)
    recipe_data = dict((policy.meta.recipe if policy.meta else {}).get("data") or {})
    root = Path(root) if root is not None else _recipe_dataset(recipe_data, source.given)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"predict: no LeRobot dataset at {root} (meta/info.json missing)")
    emb, horizon = policy.embodiment, int(policy.head.horizon)
    repo_id = repo_id or f"local/{root.name}"
    meta = LeRobotDatasetMetadata(repo_id, root=str(root))
    missing = [k for k in emb.dataset_keys() if k not in meta.features]
    if missing:
        from plug_vla.core.contracts import ContractError

        raise ContractError(
            f"predict: dataset {root} lacks keys {missing} of the policy's embodiment {emb.name}"
        )
    if episodes is not None:
        episodes_from = "--episodes"
    else:
        episodes, episodes_from = validation_episodes(policy, recipe_data, root, meta.total_episodes)
    ds = LeRobotDataset(
        repo_id,
        root=str(root),
        episodes=episodes,
        delta_timestamps=emb.delta_timestamps(meta.fps, horizon),
        return_uint8=True,
    )
    src = FrameSource(ds, emb.dataset_keys(), [c.key for c in emb.cameras()], 0)
    n = len(src) if frames <= 0 else max(1, frames)
    idx = np.unique(np.linspace(0, len(src) - 1, n).round().astype(int)).tolist()
    batch = torch.utils.data.default_collate([src[i] for i in idx])
    torch.manual_seed(seed)
    obs, target = emb.encode(batch)
    assert target is not None
    chunk = policy.predict_chunk(obs)
    refs = {vk.relative_to for vk in emb.action_keys() if vk.relative_to} | {k.key for k in emb.state_keys()}
    state_raw = {k: batch[k].numpy() for k in refs if k in batch}
    pred = emb.decode(chunk, state_raw)
    truth = emb.decode(ActionChunk(target.actions), state_raw)
    real = ~target.is_pad.numpy()  # steps inside the episode
    err = np.abs(pred - truth)[real]  # (steps, D)
    names = action_names(emb, meta.features, pred.shape[-1])
    per_dim = err.mean(0)
    norm_err = _normalized_l1(chunk, target, real)
    other = _other_instruction_error(policy, obs, target, real, list(meta.tasks.index), seed)
    out = {
        "policy_dir": str(source.path),
        "policy_kind": source.kind,
        "resolved": source.note,
        "dataset": str(root),
        "episodes": sorted({int(e) for e in batch["episode_index"].tolist()}),
        "episodes_from": episodes_from,
        "frames": idx,
        "start_index": batch["index"].tolist(),  # the dataset's global index of each chunk's first frame
        "horizon": horizon,
        "action_shape": list(pred.shape),
        "finite": bool(np.isfinite(pred).all()),
        "l1_raw": float(err.mean()),
        "action_names": names,
        "l1_raw_per_dim": {k: float(v) for k, v in zip(names, per_dim, strict=True)},
        "l1_normalized": norm_err,
        **other,
        "first_chunk": pred[0].round(5).tolist(),
        "predicted": pred.tolist(),  # (frames, H, D) raw actions, only in --out
        "recorded": truth.tolist(),
        "valid": real.tolist(),
    }
    if plot is not None:
        out["plot"] = str(plot_trajectories(out, Path(plot)))
    return out


def _recipe_dataset(data: dict[str, Any], given: Path) -> Path:
    """The first dataset the recipe trained on, or an error naming what is missing."""
    specs = list(data.get("datasets") or [])
    if not specs or not specs[0].get("root"):
        raise FileNotFoundError(
            f"predict: {given}'s recipe names no dataset (data.datasets[0].root); give one: "
            f"plug-vla predict {given} <dataset>"
        )
    root = Path(str(specs[0]["root"]))
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"predict: {given} trained on {root}, which is not a LeRobot dataset here (meta/info.json "
            f"missing); give the dataset: plug-vla predict {given} <dataset>"
        )
    return root


def validation_episodes(
    policy: Any, data: dict[str, Any], root: Path, total_episodes: int
) -> tuple[list[int] | None, str]:
    """The validation episodes of ``root`` in the split the policy trained with, and where they came
    from. ``None`` (every episode) when ``root`` is not one of its recipe's datasets or the recipe
    held none out (those episodes are then training data: the note says so)."""
    from plug_vla.data.datamodule import DataConfig, split_episodes

    specs = list(data.get("datasets") or [])
    here = root.resolve()
    i = next(
        (j for j, s in enumerate(specs) if s.get("root") and Path(str(s["root"])).resolve() == here), None
    )
    if i is None:
        return None, f"all episodes ({root} is not a dataset the policy's recipe trained on)"
    info = getattr(policy, "checkpoint_info", None) or {}
    saved = info.get("val_episodes")
    if saved is not None and i < len(saved):
        val, how = [int(e) for e in saved[i]], "the validation split the checkpoint recorded"
    else:
        frac = float(data.get("val_fraction", DataConfig.val_fraction))
        seed = int(data.get("split_seed", DataConfig.split_seed))
        eps = specs[i].get("episodes")
        eps = list(range(total_episodes)) if eps is None else [int(e) for e in eps]
        val = split_episodes(eps, frac, seed + i)[1]
        how = f"the recipe's validation split (data.val_fraction {frac}, split_seed {seed})"
    if not val:
        return (
            None,
            "all episodes: the recipe held out none (data.val_fraction 0), so these are training data",
        )
    return val, how


def action_names(emb: Any, features: dict[str, Any], dim: int) -> list[str]:
    """One name per raw action dimension: the embodiment's own (``action_names``), else the
    dataset's feature names of each action key's slice, else ``<key>[i]``."""
    own = getattr(emb, "action_names", None)
    own = own() if callable(own) else own
    if own and len(own) == dim:
        return [str(n) for n in own]
    names: list[str] = []
    for vk in emb.action_keys():
        listed = (features.get(vk.key) or {}).get("names")
        if isinstance(listed, dict):  # lerobot v2's {"motors": [...]}
            listed = next(iter(listed.values()), None)
        part = list(listed or [])[vk.start : vk.start + vk.dim]
        if len(part) != vk.dim:
            part = [f"{vk.key}[{j}]" for j in range(vk.start, vk.start + vk.dim)]
        names += [str(p) for p in part]
    return names if len(names) == dim else [f"action[{j}]" for j in range(dim)]


def plot_trajectories(out: dict[str, Any], path: Path) -> Path:
    """One panel per action dimension: the recorded action chunks (black) and the predicted ones
    (colour) at the dataset frame they start from; dots mark each chunk's first action."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pred, truth = np.asarray(out["predicted"]), np.asarray(out["recorded"])
    valid, start = np.asarray(out["valid"], dtype=bool), np.asarray(out["start_index"])
    names, d = out["action_names"], pred.shape[-1]
    fig, axes = plt.subplots(d, 1, figsize=(10, 1.8 * d + 0.6), sharex=True, squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        for i in range(len(start)):
            x = start[i] + np.arange(pred.shape[1])
            m = valid[i]
            ax.plot(x[m], truth[i, m, j], color="black", lw=1.0, alpha=0.6)
            ax.plot(x[m], pred[i, m, j], color="tab:orange", lw=0.8, alpha=0.7)
        ax.plot(start, truth[:, 0, j], "k.", ms=3, label="recorded")
        ax.plot(start, pred[:, 0, j], ".", color="tab:orange", ms=3, label="predicted")
        ax.set_ylabel(names[j], fontsize=8)
        ax.set_title(
            f"{names[j]}: mean |predicted - recorded| {out['l1_raw_per_dim'][names[j]]:.4g}", fontsize=8
        )
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel(
        f"dataset frame index (episodes {out['episodes']}, {out['episodes_from']})", fontsize=8
    )
    fig.suptitle(f"{out['policy_dir']} on {out['dataset']}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def format_dim_table(out: dict[str, Any]) -> str:
    """Per-dimension errors as a text table (raw action units), one row per action dimension."""
    rec = np.asarray(out["recorded"])[np.asarray(out["valid"], dtype=bool)]
    rows = [f"{'action dim':<24} {'mean |pred - rec|':>18} {'recorded std':>13}"]
    for j, (name, v) in enumerate(out["l1_raw_per_dim"].items()):
        rows.append(f"{name:<24} {v:>18.5f} {float(rec[:, j].std()):>13.5f}")
    rows.append(f"{'all':<24} {out['l1_raw']:>18.5f}")
    return "\n".join(rows)


def _other_instruction_error(
    policy: Any, obs: Any, target: Any, real: np.ndarray, tasks: list[str], seed: int
) -> dict[str, float]:
    """The same frames told another of the dataset's instructions: does the policy read the text?

    A policy that ignores the instruction gives the same error both ways (ratio ~1); one that reads
    it misses by far more when told another task whose actions differ (the demo: 4x). Empty when
    the dataset has one instruction.
    """
    import dataclasses

    import torch

    if len(tasks) < 2:
        return {}
    swapped = [tasks[(tasks.index(t) + 1) % len(tasks)] if t in tasks else tasks[0] for t in obs.instruction]
    torch.manual_seed(seed)
    chunk = policy.predict_chunk(dataclasses.replace(obs, instruction=tuple(swapped)))
    return {"l1_normalized_other_instruction": _normalized_l1(chunk, target, real)}


def _normalized_l1(chunk: Any, target: Any, real: np.ndarray) -> float:
    """Mean |predicted - recorded| in the policy's normalized action space, steps inside the episode."""
    import torch

    return float((chunk.actions.float().cpu() - target.actions.float()).abs()[torch.as_tensor(real)].mean())


BULK = ("first_chunk", "predicted", "recorded", "valid", "start_index")  # in --out, not on stdout


def default_plot_path(policy: str | Path) -> Path:
    """``<run>/predict/<policy or step>.png``: beside the run's other outputs (eval/)."""
    from plug_vla.compose.load import resolve_policy_path

    src = resolve_policy_path(policy)
    return src.run_dir / "predict" / f"{src.label}.png"


def cmd_predict(args: argparse.Namespace) -> int:
    from plug_vla.accel.config import accel_config, parse_overrides

    accel = parse_overrides(args.accel)
    accel_config(None, accel)  # a bad --accel fails before anything is read
    episodes = [int(e) for e in args.episodes.split(",")] if args.episodes else None
    plot = None if args.no_plot else (args.plot or default_plot_path(args.policy_dir))
    out = predict_frames(
        args.policy_dir, args.dataset, args.repo_id, args.frames, episodes, args.seed, plot, accel
    )
    from plug_vla.heads.chunking import ChunkExecution

    chunking = ChunkExecution.from_cli(args.chunking)
    if chunking is not None:  # one episode replayed through replan / ensembling / RTC
        from plug_vla.evaluation.chunk_replay import replay_episode

        out["replay"] = replay_episode(
            args.policy_dir, out["dataset"], chunking, args.repo_id, episodes[0] if episodes else 0, args.seed
        )
    text = json.dumps(out, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(f"episodes {out['episodes']} ({out['episodes_from']}), {len(out['frames'])} frames")
    print(format_dim_table(out))
    if "plot" in out:
        print(f"plot: {out['plot']}")
    summary = {k: v for k, v in out.items() if k not in BULK}
    if "replay" in summary:
        summary["replay"] = {k: v for k, v in summary["replay"].items() if k not in ("executed", "recorded")}
    print(json.dumps(summary, indent=1))
    return 0


def add_parser(sub: Any) -> None:
    s = sub.add_parser(
        "predict",
        help="offline inference on dataset frames: predicted vs recorded action chunks, per dimension",
        description="Predict action chunks on dataset frames and compare them with the recorded actions. "
        "By default: the validation episodes of the split the policy trained with, on the dataset its "
        "recipe names; prints the error per action dimension and writes a plot of predicted against "
        "recorded trajectories.",
    )
    s.add_argument(
        "policy_dir",
        metavar="POLICY",
        help="a policy directory, a training checkpoint (<run>/checkpoints/stepN) or a run directory "
        "(its final policy/, else its latest verified checkpoint)",
    )
    s.add_argument(
        "dataset",
        nargs="?",
        default=None,
        help="a LeRobot dataset folder in the policy's embodiment schema (default: the recipe's first dataset)",
    )
    s.add_argument("--repo-id", default=None)
    s.add_argument(
        "--frames",
        type=int,
        default=32,
        help="frames evenly spaced over the episodes, one chunk each (0: every frame; default %(default)s)",
    )
    s.add_argument(
        "--episodes",
        default=None,
        help="comma-separated episode indices (default: the validation episodes of the policy's split; "
        "all episodes when it held none out or the dataset is not its own)",
    )
    s.add_argument("--seed", type=int, default=0, help="torch seed for sampling heads (flow, GR00T)")
    s.add_argument("--out", default=None, help="write the full result (chunks included) as JSON here")
    s.add_argument(
        "--plot", default=None, help="the trajectory plot's PNG path (default: <run>/predict/<policy>.png)"
    )
    s.add_argument("--no-plot", action="store_true", help="write no plot")
    from plug_vla.heads.chunking import CLI_HELP

    s.add_argument(
        "--chunking",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=CLI_HELP
        + ". With it, predict also replays every frame of the first --episodes episode (default "
        "0) in order through that chunk execution and reports `replay`: executed vs recorded actions, their "
        "L1 and jerk (plug_vla/evaluation/chunk_replay.py)",
    )
    s.add_argument(
        "--accel",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="the fast path over the recipe's accel: section (plug_vla.accel.config.AccelConfig): "
        "mode=auto|off|compile|graph, kernels=auto|triton|torch, backend=inductor|aot_eager|eager",
    )
    s.set_defaults(fn=cmd_predict)

"""Training checkpoints as policies (plug_vla/compose/load.py): load, export, eval and predict.

One tiny run through the real CLI (3 steps, a checkpoint every step, a quarter of the episodes held
out) is shared by the file's tests. The references are independent of the loader: the run's own
final ``policy/`` (written by training's ``save_policy_dir``), the checkpoint's recorded split read
with ``torch.load``, and the recorded actions read from the dataset's parquet with pandas.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.conftest import run_cli

STEPS = 3


@pytest.fixture(scope="module")
def run(tiny_demo_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    cache = os.environ.get("PLUG_VLA_TEST_CACHE")  # local reruns only, as tests/conftest.py's fixtures
    run = Path(cache) / "ckpt_run" if cache else tmp_path_factory.mktemp("ckpt_run") / "run"
    if (run / "result.json").is_file():
        return run
    r = run_cli(
        "train",
        "demo/pick",
        f"++data.datasets=[{{root: '{tiny_demo_dataset}', repo_id: local/demo_pick}}]",
        f"++run.dir='{run}'",
        f"trainer.max_steps={STEPS}",
        "trainer.checkpoint_every_n_steps=1",
        "trainer.keep_checkpoints=-1",
        "data.val_fraction=0.25",
        "backbone.preset=tiny",
        "trainer.enable_progress_bar=false",
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return run


def ckpt(run: Path, step: int) -> Path:
    return run / "checkpoints" / f"step{step:07d}"


def _obs(policy: Any, root: Path) -> Any:
    """3 frames of episode 0 encoded by ``policy``'s embodiment (every step's stats are the run's)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from plug_vla.data.datamodule import FrameSource

    emb = policy.embodiment
    fps = json.loads((root / "meta" / "info.json").read_text())["fps"]
    ds = LeRobotDataset(
        "local/demo_pick",
        root=str(root),
        episodes=[0],
        delta_timestamps=emb.delta_timestamps(fps, int(policy.head.horizon)),
        return_uint8=True,
    )
    src = FrameSource(ds, emb.dataset_keys(), [c.key for c in emb.cameras()], 0)
    obs, _ = emb.encode(torch.utils.data.default_collate([src[i] for i in (0, 3, 6)]))
    return obs


def test_export_writes_the_final_policy_and_acts_as_the_checkpoint(
    run: Path, tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    from plug_vla.cli.main import main
    from plug_vla.compose.load import load_policy
    from plug_vla.compose.policy import VLAPolicy

    out3, out2 = tmp_path / "exp3", tmp_path / "exp2"
    assert main(["export", str(ckpt(run, STEPS)), str(out3)]) == 0
    assert main(["export", str(ckpt(run, 2)), str(out2)]) == 0
    # the last checkpoint's export holds what training's own policy/ holds, file for file, byte for byte
    final = run / "policy"
    files = sorted(p.relative_to(final).as_posix() for p in final.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(out3).as_posix() for p in out3.rglob("*") if p.is_file())
    for rel in files:
        if rel != "manifest.json":
            assert (out3 / rel).read_bytes() == (final / rel).read_bytes(), rel
    m_final, m_out = (json.loads((d / "manifest.json").read_text())["files"] for d in (final, out3))
    assert m_final == m_out
    # the exported directory acts as the policy restored in process from the same checkpoint
    obs, got = None, {}
    for step, out in ((STEPS, out3), (2, out2)):
        restored = load_policy(ckpt(run, step))
        obs = obs if obs is not None else _obs(restored, tiny_demo_dataset)
        got[step] = VLAPolicy.from_dir(out).predict_chunk(obs).actions.numpy()  # OFT: deterministic
        np.testing.assert_allclose(got[step], restored.predict_chunk(obs).actions.numpy(), atol=1e-6, rtol=0)
    # ... and each export is its own step's weights (step 2 is not the final policy)
    assert np.abs(got[2] - got[STEPS]).max() > 1e-4
    # a second export into a directory that holds something is refused, naming it
    with pytest.raises(FileExistsError, match=str(out3)):
        from plug_vla.compose.load import export_policy

        export_policy(ckpt(run, STEPS), out3)


def test_paths_resolve_to_a_policy_or_checkpoint_and_other_paths_are_named(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from plug_vla.cli.main import main
    from plug_vla.compose.load import resolve_policy_path

    assert resolve_policy_path(run).path == run / "policy"  # a finished run: its final policy
    assert resolve_policy_path(run / "policy").kind == "policy"
    src = resolve_policy_path(ckpt(run, 2))
    assert (src.kind, src.path, src.label, src.run_dir) == ("checkpoint", ckpt(run, 2), "step0000002", run)
    assert resolve_policy_path(run / "checkpoints").path == ckpt(run, STEPS)
    # a run without a final policy (interrupted): the checkpoint `latest` names; a corrupt one is skipped
    partial = tmp_path / "partial"
    shutil.copytree(run / "checkpoints", partial / "checkpoints")
    (partial / "config.json").write_text((run / "config.json").read_text())
    assert resolve_policy_path(partial).path == partial / "checkpoints" / ckpt(run, STEPS).name
    weights = partial / "checkpoints" / ckpt(run, STEPS).name / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8])
    src = resolve_policy_path(partial)
    assert src.path.name == "step0000002" and "latest checkpoint step0000002" in src.note
    # neither a policy, a checkpoint nor a run: one line naming the path, exit 2, for each command
    odd = tmp_path / "odd"
    odd.mkdir()
    for argv in (["predict", str(odd)], ["export", str(odd), str(tmp_path / "x")], ["serve", str(odd)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{odd} is neither a policy directory" in err, (argv, err)
    assert main(["eval", str(odd), "sim=mujoco"]) == 2
    assert f"{odd} is neither a policy directory" in capsys.readouterr().err


def test_eval_runs_a_checkpoint(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval"
    r = run_cli("eval", str(ckpt(run, 2)), "sim=mujoco", "episodes=1", "video=0", "max_steps=5", f"out={out}")
    assert r.returncode == 0, r.stderr[-4000:]
    assert json.loads((out / "summary.json").read_text())["n"] == 1


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", head
    return struct.unpack(">II", head[16:24])


def test_predict_defaults_to_the_val_split_with_per_dim_errors_and_a_plot(
    run: Path, tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    import pandas as pd

    from plug_vla.evaluation.predict import predict_frames

    # no dataset, no --episodes: the recipe's dataset, the validation episodes the checkpoint recorded
    js, png = tmp_path / "p.json", tmp_path / "p.png"
    r = run_cli("predict", str(ckpt(run, STEPS)), "--frames", "4", "--out", str(js), "--plot", str(png))
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(js.read_text())
    state = torch.load(ckpt(run, STEPS) / "trainer_state.pt", weights_only=True)
    val = state["VLADataModule"]["val_episodes"][0]
    assert len(val) == 2 and out["episodes"] == val, (out["episodes"], val)
    assert out["episodes_from"] == "the validation split the checkpoint recorded"
    # one error per action dimension, named as the dataset names them, = numpy on the parquet's actions
    info = json.loads((tiny_demo_dataset / "meta" / "info.json").read_text())
    names = info["features"]["action"]["names"]
    assert list(out["l1_raw_per_dim"]) == names == out["action_names"]
    df = pd.concat(pd.read_parquet(f) for f in sorted((tiny_demo_dataset / "data").rglob("*.parquet")))
    df = df.set_index("index")
    pred, horizon = np.asarray(out["predicted"]), out["horizon"]
    errs = []
    for i, start in enumerate(out["start_index"]):
        ep = df.loc[start, "episode_index"]
        assert ep in val
        rows = [
            start + k
            for k in range(horizon)
            if start + k in df.index and df.loc[start + k, "episode_index"] == ep
        ]
        rec = np.stack(df.loc[rows, "action"].to_numpy())
        errs.append(np.abs(pred[i, : len(rows)] - rec))
    want = np.concatenate(errs).mean(0)
    np.testing.assert_allclose([out["l1_raw_per_dim"][n] for n in names], want, atol=1e-5, rtol=0)
    for n in names:  # the printed table: a row per dimension
        assert any(line.split()[:1] == [n] for line in r.stdout.splitlines()), r.stdout
    w, h = _png_size(png)
    assert w >= 400 and h >= 300 and png.stat().st_size > 10_000, (w, h, png.stat().st_size)
    # a policy directory (the run's final one) recomputes the same split from its recipe
    res = predict_frames(run / "policy", frames=2)  # the first and the last frame: both episodes
    assert res["episodes"] == val and res["episodes_from"].startswith("the recipe's validation split")
    # explicit episodes still win
    res = predict_frames(run / "policy", tiny_demo_dataset, frames=1, episodes=[0])
    assert res["episodes"] == [0] and res["episodes_from"] == "--episodes"

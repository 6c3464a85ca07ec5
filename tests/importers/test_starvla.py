"""``plug-vla import starvla``: a tiny QwenOFT run made by StarVLA's own code (tests/fixtures/starvla,
make_fixture.py) imported through the CLI predicts StarVLA's chunk for the same images and
instructions (normalized and unnormalized, float32, within 1e-5), normalizes and unnormalizes as
StarVLA's training-time transform does (within 1e-6), and every broken input gets one clear error."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.importers.conftest import STARVLA

TOL, NORM_TOL = 1e-5, 1e-6


@pytest.fixture(scope="module")
def ref() -> dict[str, np.ndarray]:
    with np.load(STARVLA / "reference.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def policy(starvla_policy_dir: Path):  # noqa: ANN201
    from plug_vla.compose.policy import VLAPolicy

    return VLAPolicy.from_dir(starvla_policy_dir)


def pil_224(images: np.ndarray) -> np.ndarray:
    """(..., 256, 256, 3) -> (..., 224, 224, 3): PIL's default (bicubic) resize, StarVLA's
    ``resize_images`` to ``obs_image_size``; what a 224 px frame source hands the imported policy."""
    from PIL import Image

    flat = images.reshape(-1, *images.shape[-3:])
    out = [np.asarray(Image.fromarray(x).resize((224, 224))) for x in flat]
    return np.stack(out).reshape(*images.shape[:-3], 224, 224, 3)


def dataset_batch(ref: dict[str, np.ndarray]) -> dict:
    """The reference's samples as rows of the imported embodiment (upright 224 px frames, two cameras)."""
    imgs = torch.from_numpy(pil_224(ref["images"])).permute(0, 1, 4, 2, 3)  # (B, cams, 3, H, W)
    return {
        "observation.images.image": imgs[:, 0],
        "observation.images.wrist_image": imgs[:, 1],
        "task": [str(s) for s in ref["instructions"]],
    }


def test_prompt_ids_are_starvlas(policy, ref) -> None:  # noqa: ANN001
    """Suffix, CoT template, chat turn, 64 image tokens per camera and LEFT padding: the same ids."""
    ids, valid = policy.backbone.tokenize(tuple(str(s) for s in ref["instructions"]), torch.device("cpu"))
    np.testing.assert_array_equal(ids.numpy(), ref["input_ids"])
    np.testing.assert_array_equal(valid.numpy(), ref["attention_mask"].astype(bool))
    assert not bool(valid[0, 0]) and bool(valid[1, 0]), "the shorter prompt is padded on the left"
    hits = (ids == policy.backbone.action_token_id).sum(1).tolist()
    assert hits == [8, 8, 9], f"placeholder counts {hits}: the third instruction holds a 🔍 of its own"


def test_chunk_matches_starvla(policy, ref) -> None:  # noqa: ANN001
    obs, _ = policy.embodiment.encode(dataset_batch(ref), with_target=False)
    chunk = policy.predict_chunk(obs)
    assert chunk.actions.dtype == torch.float32 and tuple(chunk.actions.shape) == ref["normalized"].shape
    np.testing.assert_allclose(chunk.actions.numpy(), ref["normalized"], rtol=0, atol=TOL)
    actions = policy.embodiment.decode(chunk)
    np.testing.assert_allclose(actions, ref["actions"], rtol=0, atol=TOL)


def test_chunk_matches_starvla_from_256px_frames(policy, ref) -> None:  # noqa: ANN001
    """The reference's own 256 px frames straight to the backbone: its host resize (PIL bicubic to
    224, StarVLA's obs_image_size) and then the processor's resize (smart_resize to 256 px)."""
    obs, _ = policy.embodiment.encode(dataset_batch(ref), with_target=False)
    imgs = torch.from_numpy(ref["images"]).permute(0, 1, 4, 2, 3)
    obs = dataclasses.replace(obs, images={"image": imgs[:, 0], "wrist_image": imgs[:, 1]})
    chunk = policy.predict_chunk(obs)
    np.testing.assert_allclose(chunk.actions.numpy(), ref["normalized"], rtol=0, atol=TOL)


def test_policy_directory_carries_starvlas_eval_protocol(policy) -> None:  # noqa: ANN001
    assert policy.meta.recipe["sim"] == {"name": "libero", "protocol": "starvla"}
    assert [tuple(c.shape) for c in policy.embodiment.cameras()] == [(3, 224, 224), (3, 224, 224)]
    assert policy.embodiment.config.gripper_convention == "open_1_close_0"
    assert policy.embodiment.state_keys() == []


def test_normalization_round_trip_matches_starvla(policy, ref) -> None:  # noqa: ANN001
    emb = policy.embodiment
    raw = torch.from_numpy(ref["raw_chunk"])[None]  # (1, 8, 7)
    normed = emb.normalize_actions({"action": raw}, {})
    np.testing.assert_allclose(normed[0].numpy(), ref["raw_normalized"], rtol=0, atol=NORM_TOL)
    from plug_vla.core.contracts import ActionChunk

    back = emb.decode(ActionChunk(torch.from_numpy(ref["raw_normalized"])[None]))
    np.testing.assert_allclose(back[0], ref["raw_roundtrip"], rtol=0, atol=NORM_TOL)


def test_fine_tuning_loss_reaches_backbone_and_head(policy, ref) -> None:  # noqa: ANN001
    """The imported policy trains as it is: L1 on min_max-normalized actions, gradients into the
    VLM (through the gathered tokens) and the head."""
    batch = dataset_batch(ref)
    b = len(ref["instructions"])
    batch["action"] = torch.from_numpy(np.repeat(ref["raw_chunk"][None], b, 0))
    batch["action_is_pad"] = torch.zeros(b, 8, dtype=torch.bool)
    policy.train()
    try:
        obs, target = policy.encode(batch)
        loss, metrics = policy.compute_loss(obs, target)
        loss.backward()
    finally:
        policy.eval()
    assert torch.isfinite(loss) and "l1" in metrics
    emb = policy.backbone.language_model.embed_tokens.weight.grad
    assert emb is not None and emb.abs().sum() > 0
    assert policy.head.fc_out.weight.grad is not None and policy.head.fc_out.weight.grad.abs().sum() > 0
    policy.zero_grad(set_to_none=True)


def test_flat_action_dim_normalizes_as_starvla(ref) -> None:  # noqa: ANN001
    """A dim with min == max: StarVLA's min_max gives 0 and its inverse gives min back (no error)."""
    from plug_vla.embodiments.transforms import Normalizer

    stats = {"min": ref["degenerate_min"], "max": ref["degenerate_max"]}
    norm = Normalizer("action[0:6]", "min_max_starvla", stats, 6)
    raw = torch.from_numpy(ref["raw_chunk"][:, :6].copy())
    n = norm(raw)
    np.testing.assert_allclose(n.numpy(), ref["degenerate_normalized"], rtol=0, atol=NORM_TOL)
    assert bool((n[:, 2] == 0).all())
    back = norm.inverse(torch.from_numpy(ref["degenerate_normalized"]))
    np.testing.assert_allclose(back.numpy(), ref["degenerate_roundtrip"], rtol=0, atol=NORM_TOL)


def copy_run(tmp: Path) -> Path:
    run = tmp / "run"
    shutil.copytree(STARVLA / "run", run)
    return run


def import_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    from plug_vla.cli.main import main

    rc = main(["import", "starvla", *args])
    cap = capsys.readouterr()
    return rc, cap.out + cap.err


def test_safetensors_checkpoint_and_base_vlm_from_the_working_directory(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    starvla_policy_dir: Path,
) -> None:
    """A steps_N_model.safetensors checkpoint given as a file; config.yaml's relative base_vlm found
    from the working directory (StarVLA's playground layout): the same weights as the .pt import."""
    from safetensors.torch import load_file, save_file

    run = copy_run(tmp_path)
    pt = run / "checkpoints" / "steps_10_pytorch_model.pt"
    st = run / "checkpoints" / "steps_10_model.safetensors"
    save_file({k: v.contiguous() for k, v in torch.load(pt, weights_only=True).items()}, str(st))
    pt.unlink()
    (tmp_path / "playground" / "Pretrained_models").mkdir(parents=True)
    (tmp_path / "playground" / "Pretrained_models" / "Qwen3-VL-tiny").symlink_to(STARVLA / "Qwen3-VL-tiny")
    monkeypatch.chdir(tmp_path)
    rc, out = import_cli(capsys, str(st), str(tmp_path / "policy"))
    assert rc == 0, out
    a = load_file(str(tmp_path / "policy" / "model.safetensors"))
    b = load_file(str(starvla_policy_dir / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_missing_config_or_statistics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = copy_run(tmp_path)
    (run / "config.yaml").unlink()
    rc, out = import_cli(capsys, str(run), str(tmp_path / "p1"), "--base-vlm", str(STARVLA / "Qwen3-VL-tiny"))
    assert rc == 2 and "config.yaml: missing" in out and "two folders up" in out, out
    shutil.copy(STARVLA / "run" / "config.yaml", run / "config.yaml")
    (run / "dataset_statistics.json").unlink()
    ckpt = run / "checkpoints" / "steps_10_pytorch_model.pt"
    rc, out = import_cli(
        capsys, str(ckpt), str(tmp_path / "p2"), "--base-vlm", str(STARVLA / "Qwen3-VL-tiny")
    )
    assert rc == 2 and "dataset_statistics.json: missing" in out, out


def test_base_vlm_absent(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    run = copy_run(tmp_path)
    monkeypatch.chdir(tmp_path)
    rc, out = import_cli(capsys, str(run), str(tmp_path / "p"))
    assert rc == 2, out
    assert "framework.qwenvl.base_vlm './playground/Pretrained_models/Qwen3-VL-tiny'" in out, out
    assert "only its config.json and tokenizer" in out and "--base-vlm" in out, out


def test_state_dict_keys_and_shapes_that_do_not_match(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = copy_run(tmp_path)
    pt = run / "checkpoints" / "steps_10_pytorch_model.pt"
    sd = torch.load(pt, weights_only=True)
    vlm = str(STARVLA / "Qwen3-VL-tiny")
    bad = dict(sd)
    bad.pop("action_model.model.fc2.bias")
    bad["action_model.model.extra.weight"] = torch.zeros(1)
    torch.save(bad, pt)
    rc, out = import_cli(capsys, str(run), str(tmp_path / "p1"), "--base-vlm", vlm)
    assert rc == 2 and "action_model.model.extra.weight" in out and "no place" in out, out
    bad.pop("action_model.model.extra.weight")
    torch.save(bad, pt)
    rc, out = import_cli(capsys, str(run), str(tmp_path / "p2"), "--base-vlm", vlm)
    assert rc == 2 and "missing ['head.fc_out.bias']" in out, out
    bad = dict(sd)
    bad["action_model.model.fc2.weight"] = torch.zeros(6, sd["action_model.model.fc2.weight"].shape[1])
    torch.save(bad, pt)
    rc, out = import_cli(capsys, str(run), str(tmp_path / "p3"), "--base-vlm", vlm)
    assert rc == 2 and "head.fc_out.weight (6, 128) vs (7, 128)" in out, out


def test_show_policy_counts_starvlas_head_at_qwen3_vl_8b_size(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], starvla_policy_dir: Path
) -> None:
    """``plug-vla show policy``: parts built on the meta device. At Qwen3-VL-8B size (the qwen3_vl
    preset: huggingface.co/Qwen/Qwen3-VL-8B-Instruct config.json, whose meta build gives the published
    8,767,123,696 parameters) the head is StarVLA's 167,911,431, as StarVLA's own class builds it
    (make_fixture.py records that count in PROVENANCE.json)."""
    import json

    from plug_vla.cli.main import main

    def show(path: Path) -> dict[str, int]:
        assert main(["show", "policy", str(path)]) == 0
        rows = {}
        for line in capsys.readouterr().out.splitlines()[1:]:
            label, _, n = line.rpartition(" ")
            rows[label.strip()] = int(n.replace(",", ""))
        return rows

    tiny = show(starvla_policy_dir)
    assert tiny["head"] == sum(v for k, v in tiny.items() if k.startswith("head.")) > 0
    big = tmp_path / "er15_8b"
    big.mkdir()
    nodes = {
        "backbone": {"name": "qwen3_vl", "preset": "qwen3-vl-8b-instruct", "action_tokens": 8},
        "head": {"name": "starvla_oft", "horizon": 8},
        "embodiment": {"name": "libero_franka", "state_key": None, "action_norm": "min_max"},
    }
    (big / "config.json").write_text(json.dumps(nodes))  # a directory without weights: counted all the same
    rows = show(big)
    reference = json.loads((STARVLA / "PROVENANCE.json").read_text())["starvla_head_params_qwen3_vl_8b"]
    assert rows["head"] == reference == 167_911_431
    vlm = rows["backbone vision"] + rows["backbone language"] + rows["backbone lm_head"]
    assert vlm == 8_767_123_696 and "backbone (other)" not in rows
    assert rows["total"] == vlm + rows["head"]

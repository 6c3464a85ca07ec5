"""``plug-vla import galaxea``: a tiny G0Tiny built, run and saved by GalaxeaVLA's own code (55d09c8,
tests/fixtures/galaxea/make_fixture.py) is imported through the CLI and predicts GalaxeaVLA's action chunk
from the same raw frames, R1 Pro state, instruction and noise; its normalization round trip is
GalaxeaVLA's; G0Tiny at full size has the parameter count GalaxeaVLA's classes build."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

from plug_vla.core.config import ConfigError
from plug_vla.core.contracts import ActionChunk
from tests.conftest import run_cli

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "galaxea"
SRC = FIX / "g0tiny_tiny"
KEYS = ("left_ee_pose", "left_gripper", "right_ee_pose", "right_gripper", "torso")
SHAPES = {"head_rgb": [3, 45, 80], "left_wrist_rgb": [3, 60, 80], "right_wrist_rgb": [3, 60, 80]}
TOL = 1e-5


@pytest.fixture(scope="module")
def ref() -> dict[str, Any]:
    return torch.load(FIX / "reference.pt", weights_only=False)


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The fixture imported through the CLI, then loaded as any policy directory is."""
    from plug_vla.compose.policy import VLAPolicy

    out = tmp_path_factory.mktemp("g0tiny") / "policy"
    shapes = [f"--camera-shape={k}={','.join(map(str, v))}" for k, v in SHAPES.items()]
    res = run_cli("import", "galaxea", str(SRC), str(out), "--tokenizer", str(SRC / "tokenizer"), *shapes)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert "pattern g0tiny" in res.stdout
    return VLAPolicy.from_dir(out)


def batch_of(ref: dict[str, Any]) -> dict[str, Any]:
    """The fixture's raw inputs as dataset rows of the R1 Pro schema (what a LeRobot loader yields)."""
    batch: dict[str, Any] = {f"observation.images.{c}": img for c, img in ref["images"].items()}
    batch |= {f"observation.state.{k}": v for k, v in ref["raw_state"].items()}
    for k, v in ref["raw_action"].items():
        batch[f"action.{k}"] = v
        batch[f"action.{k}_is_pad"] = torch.zeros(v.shape[:2], dtype=torch.bool)
    batch["task"] = list(ref["instructions"])
    return batch


def split(x: torch.Tensor) -> dict[str, torch.Tensor]:
    """(.., 24) raw-layout actions -> per key, quaternions signed as the reference's (q and -q agree)."""
    dims = {"left_ee_pose": 7, "left_gripper": 1, "right_ee_pose": 7, "right_gripper": 1, "torso": 4}
    out, i = {}, 0
    for k in KEYS:
        out[k] = torch.as_tensor(x[..., i : i + dims[k]])
        i += dims[k]
    return out


def same_sign(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    s = torch.sign((a[..., 3:] * b[..., 3:]).sum(-1, keepdim=True))
    return torch.cat([a[..., :3], a[..., 3:] * s], -1)


def test_chunk_matches_galaxea(imported: Any, ref: dict[str, Any]) -> None:
    """Raw frames + state + instruction -> the same tokens, pixels, proprio and 10-step chunk."""
    obs, _ = imported.embodiment.encode(batch_of(ref))
    bb = imported.backbone
    ids, valid = bb.tokenize(obs.instruction, bb.device)
    assert torch.equal(ids, ref["input_ids"]) and torch.equal(valid, ref["attention_mask"])
    pixels, _ = bb.camera_pixels(obs)  # torchvision's uint8 resize to the tower's size, as GalaxeaVLA's
    torch.testing.assert_close(pixels, ref["pixel_values"], atol=1e-6, rtol=0)
    torch.testing.assert_close(obs.state, ref["proprio"], atol=1e-6, rtol=0)
    with torch.no_grad():
        chunk = imported.predict_chunk(obs, noise=ref["noise"])
    assert chunk.actions.shape == ref["chunk"].shape == (2, 32, 24)
    torch.testing.assert_close(chunk.actions, ref["chunk"], atol=TOL, rtol=0)
    # the chunk back in the robot's layout, with the current state, as GalaxeaVLA's postprocess
    state = {f"observation.state.{k}": v for k, v in ref["raw_state"].items()}
    got = split(imported.embodiment.decode(ActionChunk(chunk.actions, normalized=True), state))
    for k in KEYS:
        want = ref["chunk_post"][k]
        g = same_sign(got[k], want) if k.endswith("ee_pose") else got[k]
        torch.testing.assert_close(g, want, atol=TOL, rtol=1e-6, msg=k)


def test_normalization_round_trip_matches_galaxea(imported: Any, ref: dict[str, Any]) -> None:
    """normalize (relative pose, relative torso, 6D rows, q01/q99 stepwise, 0/100 grippers) then
    unnormalize with the current state: GalaxeaVLA's numbers within 1e-6."""
    emb = imported.embodiment
    obs, target = emb.encode(batch_of(ref))
    torch.testing.assert_close(obs.state, ref["proprio"], atol=1e-6, rtol=0)
    # normalized targets: stepwise stats of the first chunk steps span ~1e-2, so the last-bit difference
    # between inv(T_s) @ T_a (GalaxeaVLA, 4x4 inverse and quaternion round trips) and R_s^T (p_a - p_s)
    # (ours) is magnified up to ~1e3 times; unnormalized, the two agree to float32 rounding (below)
    torch.testing.assert_close(target.actions, ref["norm_action"], atol=1e-3, rtol=0)
    state = {f"observation.state.{k}": v for k, v in ref["raw_state"].items()}
    back = split(emb.decode(ActionChunk(target.actions, normalized=True), state))
    for k in KEYS:
        want = ref["roundtrip_action"][k]
        g = same_sign(back[k], want) if k.endswith("ee_pose") else back[k]
        # 1e-6 absolute, and relative for the grippers' 0..100 values (float32 spacing there is ~4e-6)
        torch.testing.assert_close(g, want, atol=1e-6, rtol=1e-6, msg=k)


def test_full_size_parameter_count(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """G0Tiny at g0tiny.yaml size on the meta device: 405,279,288 parameters, as GalaxeaVLA builds it
    (the fixture script counted its GalaxeaZeroPolicy; the proprio mixture is the action mixture),
    both from the components and as ``plug-vla show policy`` prints it for a config-only directory."""
    import json

    from plug_vla.backbones.smolvlm import SmolVLMBackbone, SmolVLMBackboneConfig
    from plug_vla.cli.main import main
    from plug_vla.embodiments.r1pro_eef_torso import R1ProEefTorso, R1ProEefTorsoConfig
    from plug_vla.heads.base import HeadSpec
    from plug_vla.heads.flow import FlowHead, FlowHeadConfig

    ref_count = torch.load(FIX / "reference.pt", weights_only=False)["full_param_count"]
    assert ref_count == 405_279_288
    emb = R1ProEefTorso(R1ProEefTorsoConfig(convention="g0tiny"))
    with torch.device("meta"):
        bb = SmolVLMBackbone(SmolVLMBackboneConfig(preset="g0tiny", prefix="g0tiny"), emb.schema)
        spec = HeadSpec(
            feature_dim=bb.feature_dim,
            action_dim=emb.model_action_dim,
            state_dim=emb.model_state_dim,
            backbone_has_lm=True,
            backbone_layers=bb.num_layers_exposed(),
            backbone_kv_dim=bb.kv_dim,
        )
        head = FlowHead(FlowHeadConfig(preset="g0tiny"), spec)
    n = sum(p.numel() for p in {id(p): p for m in (bb, head) for p in m.parameters()}.values())
    assert n == ref_count
    nodes = {
        "backbone": {"name": "smolvlm", "preset": "g0tiny", "prefix": "g0tiny"},
        "head": {"name": "flow", "preset": "g0tiny"},
        "embodiment": {"name": "r1pro_eef_torso", "convention": "g0tiny"},
    }
    (tmp_path / "config.json").write_text(json.dumps(nodes))  # no weights: counted all the same
    assert main(["show", "policy", str(tmp_path)]) == 0
    rows = {}
    for line in capsys.readouterr().out.splitlines()[1:]:
        label, _, count = line.rpartition(" ")
        rows[label.strip()] = int(count.replace(",", ""))
    assert rows["total"] == ref_count == rows["backbone"] + rows["head"]


def test_import_errors(tmp_path: Path) -> None:
    """Each missing or wrong input gets one message naming the file and what to do."""
    from plug_vla.importers.galaxea import convert

    tok = SRC / "tokenizer"
    for name, words in (("dataset_stats.json", "normalization statistics"), ("model.pt", "weights")):
        bad = tmp_path / f"no_{name}"
        shutil.copytree(SRC, bad)
        (bad / name).unlink()
        with pytest.raises(ConfigError, match=rf"no {name.replace('.', '[.]')}.*{words}"):
            convert(bad, tokenizer=tok, camera_shapes=SHAPES)
    with pytest.raises(ConfigError, match="no ema_model.pt"):
        convert(SRC, tokenizer=tok, weights="ema", camera_shapes=SHAPES)
    with pytest.raises(ConfigError, match="--tokenizer"):
        convert(SRC, camera_shapes=SHAPES)  # the config.yaml's tokenizer path is not a folder here
    # weights from another network: the first mismatching keys and shapes are named
    bad = tmp_path / "wrong_shapes"
    shutil.copytree(SRC, bad)
    sd = torch.load(bad / "model.pt", weights_only=True)
    sd["model.proprio_encoder.weight"] = torch.zeros(6, 20)
    sd["model.joint_model.mixtures.proprio.norm.weight"] = sd["model.joint_model.mixtures.action.norm.weight"]
    torch.save(sd, bad / "model.pt")
    with pytest.raises(ConfigError, match=r"head\.expert\.proprio_encoder\.weight \(6, 20\) vs \(6, 24\)"):
        convert(bad, tokenizer=tok, camera_shapes=SHAPES)
    del sd["model.action_decoder.proj.1.bias"]
    sd["model.proprio_encoder.weight"] = torch.zeros(6, 24)
    torch.save(sd, bad / "model.pt")
    with pytest.raises(ConfigError, match=r"missing \['head\.expert\.action_decoder\.proj\.1\.bias'\]"):
        convert(bad, tokenizer=tok, camera_shapes=SHAPES)


def test_training_loss_matches_galaxea(imported: Any, ref: dict[str, Any]) -> None:
    """The flow-matching loss at fixed times and noise: GalaxeaZero.forward runs VLM, proprio and action
    tokens in one joint pass; ours runs the backbone, then the proprio token, then the actions against
    their K/V, which must be the same function (x_t = (1 - 0.999 t) noise + t a, target a - 0.999 noise)."""
    obs, target = imported.embodiment.encode(batch_of(ref))
    head = imported.head
    with torch.no_grad():
        feats = imported.backbone.encode(obs, want_layer_kv=True)
        ctx = head.g0tiny_context(feats, obs.state)
        v, u = head.expert.flow_loss_terms(
            ref["norm_action"], ctx, t=ref["train_t"], noise=ref["train_noise"]
        )
    torch.testing.assert_close(((v - u) ** 2).mean(), ref["train_loss"], atol=1e-5, rtol=1e-6)
    # and the head's own loss runs on the same path (random draws), finite and differentiable
    loss = head.loss(imported.backbone.encode(obs, want_layer_kv=True), obs, target).loss
    assert torch.isfinite(loss) and loss.requires_grad

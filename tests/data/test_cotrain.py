"""VLM co-training: the policy adds loss_scale x the backbone's next-token loss on image+text pairs.

The VLM loss is checked against transformers' own ``labels=`` loss of the same model, the policy's
training step against the sum of its two parts, and the configurations that cannot co-train
(no language model, a bidirectional prefix) refuse instead of training on a leaked answer.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from plug_vla.compose.build import build_policy
from plug_vla.core.config import ConfigError
from plug_vla.core.contracts import split_cotrain_batch
from plug_vla.core.registry import BACKBONES
from plug_vla.data.datamodule import VLMCotrainConfig, llava_rows

from .conftest import TINY, libero
from .test_datamodule import H, dm_for

QWEN = {"name": "qwen3_vl", "preset": "tiny", "image_size": 16}


def _pairs(tmp_path: Path, n: int = 4) -> Path:
    from torchvision.io import write_png

    g = torch.Generator().manual_seed(0)
    rows = []
    for i in range(n):
        write_png(
            torch.randint(0, 255, (3, 18, 22), dtype=torch.uint8, generator=g), str(tmp_path / f"im{i}.png")
        )
        rows.append(
            {
                "image": f"im{i}.png",
                "prompt": f"what is in picture {i}?",
                "answer": ["a cube", "a bowl"][i % 2],
            }
        )
    (tmp_path / "vlm.jsonl").write_text("\n".join(json.dumps(r) for r in rows))
    return tmp_path / "vlm.jsonl"


def _policy_and_batch(libero_root: Path, tmp_path: Path) -> tuple[torch.nn.Module, dict]:
    vlm = VLMCotrainConfig(path=str(_pairs(tmp_path)), batch_size=2, loss_scale=0.1, image_size=(16, 16))
    emb = libero()
    dm = dm_for([libero_root], emb, val_fraction=0.0, cache_decoded=True, vlm=vlm)
    dm.setup()
    batch = next(iter(dm.train_dataloader()))
    if isinstance(batch, tuple):
        batch = batch[0]
    torch.manual_seed(0)
    cfg = {
        "backbone": QWEN,
        "head": {"name": "oft", "preset": "tiny", "horizon": H},
        "embodiment": {"name": "libero_franka", "image_shapes": {"image": TINY, "wrist_image": TINY}},
    }
    return build_policy(cfg, stats=emb.stats), batch


def test_training_step_adds_scaled_vlm_loss(libero_root: Path, tmp_path: Path) -> None:
    policy, batch = _policy_and_batch(libero_root, tmp_path)
    policy.eval()  # no dropout: the parts and the sum are computed on identical graphs
    total = policy.training_step(batch, 0)
    vla, vlm = split_cotrain_batch(batch)
    obs, target = policy.encode(dict(vla))
    action_loss, _ = policy.compute_loss(obs, target)
    vlm_loss = policy.backbone.vlm_loss(vlm["image"], list(vlm["prompt"]), list(vlm["answer"]))
    assert vlm["loss_scale"] == 0.1
    assert torch.isfinite(vlm_loss) and vlm_loss > 0
    torch.testing.assert_close(total, action_loss + 0.1 * vlm_loss)
    assert policy.training_step(dict(vla), 0).item() == pytest.approx(action_loss.item())  # plain batch
    policy.zero_grad()
    vlm_loss.backward()
    bb = policy.backbone
    for name, p in (("vision", next(bb.vlm.model.visual.parameters())), ("lm_head", bb.lm_head.weight)):
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_vlm_loss_equals_transformers_labels_loss() -> None:
    """Our tokens, pixels and positions through transformers' own loss: answer tokens only."""
    from plug_vla.backbones.qwen_vl_common import patchify
    from plug_vla.core.contracts import Observation
    from tests.backbones.vlm_util import schema

    torch.manual_seed(0)
    bb = BACKBONES.get("qwen3_vl")(BACKBONES.get("qwen3_vl").Config(preset="tiny", image_size=16), schema())
    bb.eval()
    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (2, 3, 24, 20), dtype=torch.uint8, generator=g)
    prompts, answers = ["what is here?", "name the object"], ["a red cube", "bowl"]
    ours = bb.vlm_loss(images, prompts, answers)

    rows, labels = [], []
    for p, a in zip(prompts, answers, strict=True):
        pre = bb.tokenizer(bb.render_prompt(p, n_images=1))["input_ids"]
        ans = bb.tokenizer(a + bb.tokenizer.eos_token, add_special_tokens=False)["input_ids"]
        rows.append(pre + ans)
        labels.append([-100] * len(pre) + ans)
    n = max(map(len, rows))
    ids = torch.tensor([r + [bb.pad_id] * (n - len(r)) for r in rows])
    lab = torch.tensor([r + [-100] * (n - len(r)) for r in labels])
    mask = torch.tensor([[1] * len(r) + [0] * (n - len(r)) for r in rows])
    # the action prefix's own resize + normalization, the front camera's slot
    obs = Observation(
        images={"front": images, "wrist": images},
        image_masks={},
        state=torch.zeros(2, 4),
        instruction=("", ""),
    )
    px = bb.camera_pixels(obs)[0][:, 0]
    flat, grid = patchify(px, bb.patch_size, bb.merge_size, bb.temporal_patch_size)
    kinds = (ids == bb.image_token_id).int()  # 1 = image token, as the processor marks them for M-RoPE
    ref = bb.vlm(
        input_ids=ids,
        attention_mask=mask,
        pixel_values=flat,
        image_grid_thw=grid,
        mm_token_type_ids=kinds,
        labels=lab,
    ).loss
    # transformers averages over the label tokens of the whole batch, as vlm_loss does
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)


def test_vlm_loss_learns() -> None:
    from tests.backbones.vlm_util import schema

    torch.manual_seed(0)
    bb = BACKBONES.get("qwen3_vl")(BACKBONES.get("qwen3_vl").Config(preset="tiny", image_size=16), schema())
    images = torch.randint(
        0, 256, (2, 3, 16, 16), dtype=torch.uint8, generator=torch.Generator().manual_seed(2)
    )
    args = (images, ["what is this?", "what is this?"], ["a cube", "a bowl"])
    opt = torch.optim.Adam(bb.parameters(), lr=3e-3)
    first = None
    for _ in range(15):
        loss = bb.vlm_loss(*args)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert bb.vlm_loss(*args).item() < 0.5 * first  # the answers depend on the image: it must learn them


@pytest.mark.parametrize(
    ("name", "extra"), [("smolvlm", {"prefix": "smolvla", "image_size": 32}), ("timm", {"preset": "tiny"})]
)
def test_cotraining_refused_without_a_causal_lm(name: str, extra: dict) -> None:
    from tests.backbones.vlm_util import schema

    cls = BACKBONES.get(name)
    cfg = {"preset": "tiny", **extra}
    bb = cls(cls.Config(**cfg), schema())
    with pytest.raises(ConfigError, match="causal"):
        bb.vlm_loss(torch.zeros(1, 3, 16, 16, dtype=torch.uint8), ["q"], ["a"])


def test_llava_conversations_become_pairs(tmp_path: Path) -> None:
    items = [
        {
            "image": "coco/1.jpg",
            "conversations": [
                {"from": "human", "value": "<image>\nWhat is on the table?"},
                {"from": "gpt", "value": "A cup."},
                {"from": "human", "value": "What colour?"},
                {"from": "gpt", "value": "Red."},
            ],
        },
        {"conversations": [{"from": "human", "value": "text only"}, {"from": "gpt", "value": "skipped"}]},
    ]
    rows = llava_rows(items, tmp_path / "x.json")
    assert rows == [
        {"image": "coco/1.jpg", "prompt": "What is on the table?", "answer": "A cup."},
        {"image": "coco/1.jpg", "prompt": "What colour?", "answer": "Red."},
    ]

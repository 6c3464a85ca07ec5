"""``plug-vla chat``: the backbone's own language model answers, through the CLI parser in process.

A tiny random Qwen3-VL (Embodied-R1.5's architecture) saved as a hub folder with its transformers
processor (tests/backbones/vlm_util.py), and a policy directory built on it. The reference for every
answer is the transformers model's own ``generate`` (greedy), called here on the processor's inputs
rendered without the code under test; the answers are random bytes, but they must be the same bytes.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from plug_vla.cli.chat import EXAMPLES
from plug_vla.cli.main import main
from tests.backbones.vlm_util import save_tiny_pretrained
from tests.conftest import REPO
from tests.serve.conftest import TINY_RECIPE, synthetic_stats

DOC = REPO / "docs" / "EVAL.md"
DOC_MODEL, DOC_POLICY, DOC_IMAGE = "models/Embodied-R1.5", "runs/libero-goal/policy", "scene.png"


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, Any]:
    folder = tmp_path_factory.mktemp("chat") / "tiny_qwen3_vl"
    model, processor = save_tiny_pretrained("qwen3_vl", folder, seed=0)
    return folder, model, processor


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from PIL import Image

    path = tmp_path_factory.mktemp("chat_img") / "scene.png"
    pixels = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path)
    return path


@pytest.fixture(scope="module")
def vlm_policy_dir(tmp_path_factory: pytest.TempPathFactory, tiny_vlm: tuple[Path, Any, Any]) -> Path:
    """A policy whose backbone is the tiny VLM folder (weights untouched), its LM head frozen."""
    from plug_vla.compose.build import build_policy

    folder = tiny_vlm[0]
    recipe = {
        **TINY_RECIPE,
        "backbone": {"name": "qwen3_vl", "pretrained": str(folder), "freeze": ["vlm.lm_head.*"]},
    }
    torch.manual_seed(0)
    policy = build_policy(recipe, stats=synthetic_stats())
    return policy.save_policy_dir(tmp_path_factory.mktemp("chat_policy") / "policy")


def reference(model: Any, processor: Any, image: Path, question: str, n: int) -> tuple[str, list[int]]:
    """transformers alone: the chat template's text, the processor's tensors, greedy ``generate``."""
    from PIL import Image

    content = [{"type": "image"}, {"type": "text", "text": question}]
    text = processor.apply_chat_template(
        [{"role": "user", "content": content}], tokenize=False, add_generation_prompt=True
    )
    with Image.open(image) as im:
        inputs = processor(text=[text], images=[im.convert("RGB")], return_tensors="pt")
    with torch.no_grad():
        out = model.generate(**inputs, max_new_tokens=n, do_sample=False)
    new = out[0, inputs["input_ids"].shape[1] :].tolist()
    return processor.decode(new, skip_special_tokens=True), new


def chat(argv: list[str], capsys: Any) -> tuple[int, str, str]:
    rc = main(["chat", *argv])
    got = capsys.readouterr()
    return rc, got.out, got.err


def doc_commands() -> list[str]:
    """The ``plug-vla chat`` lines of EVAL.md's chat section."""
    section = DOC.read_text().split("## The backbone as a VLM", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    return [ln.strip() for b in blocks for ln in b.splitlines() if ln.strip().startswith("plug-vla chat ")]


def test_docs_chat_commands_answer_what_generate_answers(
    tiny_vlm: tuple[Path, Any, Any], vlm_policy_dir: Path, image: Path, capsys: Any
) -> None:
    """Each command of the docs, run as written (paths swapped for the tiny folder, policy, image):
    the printed answer is the model's own greedy ``generate``; the policy says its LM head was frozen."""
    folder, model, processor = tiny_vlm
    cmds = doc_commands()
    assert [DOC_MODEL in c for c in cmds] == [True, False] and DOC_POLICY in cmds[1], cmds
    assert cmds == [ln.strip() for ln in EXAMPLES.splitlines()[1:] if ln.strip()]  # --help shows them
    for cmd in cmds:
        argv = [
            {DOC_MODEL: str(folder), DOC_POLICY: str(vlm_policy_dir), DOC_IMAGE: str(image)}.get(a, a)
            for a in shlex.split(cmd)[2:]
        ]
        n = int(argv[argv.index("--max-new-tokens") + 1])
        want, ids = reference(model, processor, image, argv[-1], n)
        assert len(ids) >= 8 and want.strip(), "the tiny model must say something for the check to bite"
        rc, out, err = chat(argv, capsys)
        assert rc == 0, err
        assert out == want + "\n", cmd
        if DOC_POLICY in cmd:
            assert "LM head was frozen" in err and "backbone.freeze ['vlm.lm_head.*']" in err, err


def test_max_new_tokens_bounds_the_answer(tiny_vlm: tuple[Path, Any, Any], image: Path, capsys: Any) -> None:
    folder, model, processor = tiny_vlm
    _, ids = reference(model, processor, image, "where is the bowl?", 8)
    assert len(ids) == 8  # no end token within 8: the bound is what stops it
    rc, out, err = chat(
        [str(folder), "--image", str(image), "--max-new-tokens", "3", "where is the bowl?"], capsys
    )
    assert rc == 0, err
    assert out == processor.decode(ids[:3], skip_special_tokens=True) + "\n"  # greedy: the first 3 of 8
    assert out != processor.decode(ids, skip_special_tokens=True) + "\n"


def test_a_random_init_policy_chats_through_its_familys_processor(
    tmp_path: Path, image: Path, capsys: Any
) -> None:
    """A preset backbone (no processor files): the answer equals generate on the policy's own VLM
    weights with the Qwen3-VL processor the backbone tests configure for the tiny preset."""
    from plug_vla.compose.build import build_policy
    from tests.backbones.vlm_util import tiny_processor

    torch.manual_seed(5)
    policy = build_policy(
        {**TINY_RECIPE, "backbone": {"name": "qwen3_vl", "preset": "tiny"}}, stats=synthetic_stats()
    )
    policy_dir = policy.save_policy_dir(tmp_path / "policy")
    bb = policy.backbone
    want, ids = reference(bb.vlm.eval(), tiny_processor("qwen3_vl", bb.tokenizer), image, "hello", 8)
    assert len(ids) == 8
    rc, out, err = chat([str(policy_dir), "--image", str(image), "--max-new-tokens", "8", "hello"], capsys)
    assert rc == 0, err
    assert out == want + "\n"
    assert "stand-in tokenizer" in err, err


def test_a_timm_policy_is_not_a_language_model(tmp_path: Path, image: Path, capsys: Any) -> None:
    from plug_vla.compose.build import build_policy

    policy_dir = build_policy(TINY_RECIPE, stats=synthetic_stats()).save_policy_dir(tmp_path / "timm_policy")
    rc, out, err = chat([str(policy_dir), "--image", str(image), "hello"], capsys)
    assert rc == 2 and not out
    assert "backbone 'timm'" in err and "is not a language model" in err, err


def test_a_pointing_answer_is_printed_in_pixels_of_the_first_image(
    tiny_vlm: tuple[Path, Any, Any], image: Path, capsys: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The printing only: generate is replaced by a fixed Embodied-R1.5 answer (a random model points nowhere)."""
    import plug_vla.evaluation.chat as chat_mod

    answer = '<answer>[{"point_2d": [500, 250], "label": "bowl"}]</answer>'
    monkeypatch.setattr(chat_mod, "generate", lambda *a, **k: (answer, []))
    rc, out, err = chat([str(tiny_vlm[0]), "--image", str(image), "Point to the bowl."], capsys)
    assert rc == 0, err
    assert out.splitlines() == [
        answer,
        f"point 1: x=16.0 y=6.0 px in {image} (32x24; point_2d [500, 250] of 1000)",
    ]


def test_point_2d_answers_become_pixels() -> None:
    """Embodied-R1.5's pointing answer: JSON with point_2d in [0, 1000] inside <answer> tags."""
    from plug_vla.evaluation.chat import parse_points

    text = (
        '<think>"point_2d": [1, 1] is not it</think><answer>[{"point_2d": [500, 250], "label": "bowl"}, '
        '{"point_2d": [100.5, 900, 0.42]}]</answer>'
    )
    pts = parse_points(text, width=640, height=480)
    assert [p.pixel for p in pts] == [(320.0, 120.0), pytest.approx((64.32, 432.0))]
    assert [p.depth for p in pts] == [None, 0.42]
    assert [p.pixel for p in parse_points('{"point_2d": [1000, 0]}', 200, 100)] == [(200.0, 0.0)]

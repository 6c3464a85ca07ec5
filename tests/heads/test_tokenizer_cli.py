"""``plug-vla tokenizer fit`` on the recorded demo task, and FAST's round trip on those real chunks.

The chunks are the MuJoCo expert's actions, normalized exactly as training normalizes them (the
function ``plug-vla train`` fits FAST with). The bound is the tokenizer's own quantization bound
(see fast_tokenizer.py); chunks are encoded by a tokenizer fitted on other episodes, so the check
is not only on the fit data.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from plug_vla.cli import main
from plug_vla.cli.tokenizer import chunks_for_recipe, fit_report
from plug_vla.compose.recipes import compose_recipe, resolve
from plug_vla.core.config import bind
from plug_vla.core.contracts import ContractError
from plug_vla.heads.base import HeadSpec
from plug_vla.heads.fast import FastHead
from plug_vla.heads.fast_tokenizer import FastTokenizer
from tests.conftest import run_cli


def data_override(root: Path) -> str:
    return f"++data.datasets=[{{root: '{root}', repo_id: local/demo_pick}}]"


@pytest.fixture(scope="module")
def fitted(tiny_demo_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("tok") / "fast"
    r = run_cli(
        "tokenizer",
        "fit",
        "demo/pick",
        "head=fast",
        data_override(tiny_demo_dataset),
        "--out",
        str(out),
        "--vocab-size",
        "300",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r.stdout


def test_fit_writes_a_loadable_tokenizer_and_reports(
    fitted: tuple[Path, str], tiny_demo_dataset: Path
) -> None:
    out, stdout = fitted
    assert FastTokenizer.exists(out) and (out / "report.json").is_file()
    report = json.loads((out / "report.json").read_text())
    tok = FastTokenizer.load(out)
    assert (tok.horizon, tok.action_dim, tok.requested_vocab) == (
        report["horizon"],
        report["action_dim"],
        300,
    )
    assert report["clipped_values"] == 0 and report["decoded_valid"] == 1.0
    frames = json.loads((tiny_demo_dataset / "meta" / "info.json").read_text())["total_frames"]
    assert report["chunks"] == frames > 50  # every frame of the dataset starts a chunk
    assert report["max_abs_error"] <= report["error_bound"] == pytest.approx(tok.error_bound())
    assert report["compression_ratio"] > 1.5
    assert f"compression ratio {report['compression_ratio']:.2f}" in stdout


def test_real_demo_chunks_round_trip_within_the_bound(tiny_demo_dataset: Path) -> None:
    """Fit on the first 5/6 of the chunks (episode order), round-trip the rest: within the
    quantization bound, RMS over time <= 1/(2 scale)."""
    cfg = resolve(compose_recipe("demo/pick", ["head=fast", data_override(tiny_demo_dataset)]))
    every = chunks_for_recipe(cfg)[0].numpy()
    cut = len(every) * 5 // 6
    fit_on, held_out = every[:cut], every[cut:]
    assert np.abs(held_out).max() > 0.5, "normalized demo actions should span a real range"
    tok = FastTokenizer(fit_on.shape[1], fit_on.shape[2], scale=10.0, vocab_size=1024).fit(fit_on)
    rep = fit_report(tok, held_out)
    ids, clipped = tok.encode(held_out)
    y, valid = tok.decode(ids)
    keep = np.ones(len(held_out), dtype=bool)
    if clipped:  # values outside the fit range are clipped; the bound holds for the others
        ints = tok.quantize(held_out) - tok.min_token
        keep = ((ints >= 0) & (ints < tok.num_symbols)).all(axis=1)
    assert valid.all() and keep.mean() > 0.9
    err = np.abs(y - held_out)[keep]
    assert err.max() <= tok.error_bound() + 1e-9
    assert np.sqrt((err**2).mean(axis=1)).max() <= 1 / (2 * tok.scale) + 1e-9
    assert tok.error_bound() <= math.sqrt(tok.horizon) / (2 * tok.scale)
    print(
        f"\nFAST on held-out demo chunks ({len(held_out)} x {tok.horizon} x {tok.action_dim}): "
        f"{rep['tokens_per_chunk']:.2f} tokens/chunk, ratio {rep['compression_ratio']:.2f}, "
        f"max err {rep['max_abs_error']:.4f} (bound {tok.error_bound():.4f}), RMS {rep['rms_error']:.4f}, "
        f"clipped {clipped}"
    )


def test_training_reuses_the_fitted_tokenizer(
    fitted: tuple[Path, str], tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    """``head.tokenizer=<folder>`` skips the fit: the policy ships that tokenizer (vocab 300, not the
    head's own 1024)."""
    out, _ = fitted
    run = tmp_path / "run"
    threads = torch.get_num_threads()
    try:  # in-process (the executable itself ran in the fixture): saves an interpreter start
        rc = main(
            [
                "train",
                "demo/pick",
                "head=fast",
                f"head.tokenizer={out}",
                "backbone.preset=tiny",
                data_override(tiny_demo_dataset),
                f"++run.dir='{run}'",
                "trainer.max_steps=1",
                "trainer.enable_progress_bar=false",
            ]
        )
    finally:
        torch.set_num_threads(threads)
    assert rc == 0
    shipped = run / "policy" / "assets" / "head"
    assert FastTokenizer.load(shipped).requested_vocab == 300
    assert (shipped / "fast_bpe.json").read_text() == (out / "fast_bpe.json").read_text()
    with pytest.raises(ContractError, match="no fitted FAST tokenizer"):
        FastHead(
            bind(FastHead.Config, {"preset": "tiny", "tokenizer": str(tmp_path)}),
            HeadSpec(8, FastTokenizer.load(out).action_dim, 5),
        )
    again = FastHead(
        bind(FastHead.Config, {"preset": "tiny", "tokenizer": str(out)}),
        HeadSpec(8, FastTokenizer.load(out).action_dim, 5),
    )
    assert not again.needs_fit and again.tokenizer.requested_vocab == 300

"""Every ``plug-vla`` command shown in docs/data.md, run as written (only the dataset path swapped for
a real lerobot-written dataset in the layout the example names: LIBERO, agentview camera at 128 px,
wrist camera at LIBERO's 256 px)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from plug_vla.embodiments.libero_franka import LiberoFranka
from tests.conftest import REPO

DOC = REPO / "docs" / "data.md"


def doc_commands() -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)```", DOC.read_text(), flags=re.S)
    lines = " ".join(b.replace("\\\n", " ") for b in blocks).replace("\n", " \n ").split("\n")
    return [" ".join(line.split()) for line in lines if line.strip().startswith("plug-vla ")]


def test_docs_data_lists_its_commands() -> None:
    cmds = doc_commands()
    assert [c.split()[2] for c in cmds] == ["inspect", "validate", "stats", "view"], cmds


@pytest.fixture(scope="module")
def my_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from plug_vla.data.synthetic import write_synthetic_dataset

    emb = LiberoFranka(LiberoFranka.Config(image_shapes={"image": [3, 128, 128]}))
    return write_synthetic_dataset(emb, tmp_path_factory.mktemp("docs") / "my_dataset", episodes=2, frames=10)


@pytest.mark.parametrize("n", range(4))
def test_docs_data_command_runs_as_written(
    n: int,
    my_dataset: Path,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from plug_vla.cli.main import main

    cmd = doc_commands()[n]
    argv = shlex.split(cmd.replace("/data/my_dataset", str(my_dataset)), comments=True)[1:]
    monkeypatch.chdir(tmp_path)  # data view writes under ./outputs
    assert main(argv) == 0, (cmd, capsys.readouterr())
    out = capsys.readouterr().out
    want = {
        "inspect": "v3.0",
        "validate": "no problems",
        "stats": '"action:action:0:6"',
        "view": "episode_0.png",
    }
    assert want[argv[1]] in out, out
    if argv[1] == "view":
        assert (tmp_path / "outputs" / "data_view" / "my_dataset" / "episode_0.mp4").stat().st_size > 1000

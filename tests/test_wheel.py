"""The wheel installs like a package: built from the source tree, installed without dependencies
into a fresh virtual environment (layered on this one's site-packages through a ``.pth`` file, so
torch and friends come from here but ``plug_vla`` comes only from the wheel), and run from a folder
outside the checkout: ``plug-vla recipes``, ``plug-vla validate demo/pick`` and one tiny training step.
A recipe or an asset missing from the package data fails here, not in a user's first command."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def wheel_env(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv holding only the plug_vla wheel; its bin/ folder."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"  # build from a copy, so no build/ or *.egg-info lands in the checkout
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "plug_vla", src / "plug_vla", ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip"]
    run = {"capture_output": True, "text": True, "timeout": 600}
    r = subprocess.run(
        [*pip, "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(root), str(src)], **run
    )
    assert r.returncode == 0, r.stderr[-3000:]
    (wheel,) = root.glob("plug_vla-*.whl")
    venv = root / "venv"
    r = subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], **run)
    assert r.returncode == 0, r.stderr[-3000:]
    py = venv / "bin" / "python"
    site = Path(
        subprocess.check_output(
            [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], text=True
        ).strip()
    )
    # this venv's packages after the wheel's own; .pth files there are not run, so the editable
    # checkout's finder stays out and plug_vla can only come from the wheel
    (site / "_test_venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = subprocess.run(
        [*pip, "--python", str(py), "install", "-q", "--no-deps", "--no-index", str(wheel)], **run
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return venv / "bin"


def plug_vla(bin_dir: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(
        [str(bin_dir / "plug-vla"), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=900
    )


def test_wheel_carries_the_recipes_and_runs_outside_the_checkout(
    wheel_env: Path, tiny_demo_dataset: Path, tmp_path: Path
) -> None:
    where = subprocess.run(
        [str(wheel_env / "python"), "-c", "import plug_vla; print(plug_vla.__file__)"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert where.returncode == 0, where.stderr
    assert not Path(where.stdout.strip()).is_relative_to(REPO), (
        f"plug_vla came from the checkout: {where.stdout}"
    )

    r = plug_vla(wheel_env, tmp_path, "recipes")
    assert r.returncode == 0, r.stderr[-3000:]
    for name in ("demo/pick", "libero/er15_oft", "real/g0tiny_r1pro"):
        assert name in r.stdout, r.stdout

    r = plug_vla(wheel_env, tmp_path, "validate", "demo/pick")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "recipe demo/pick: valid" in r.stdout

    r = plug_vla(
        wheel_env, tmp_path, "train", "demo/pick",
        f"++data.datasets=[{{root: '{tiny_demo_dataset}', repo_id: local/demo_pick}}]",
        f"++run.root='{tmp_path / 'runs'}'",
        "trainer.max_steps=1", "trainer.enable_progress_bar=false",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads(r.stdout[r.stdout.index("{") :])
    assert result["steps"] == 1
    assert (Path(result["run_dir"]) / "policy" / "model.safetensors").is_file()

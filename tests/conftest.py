"""Session-wide fixtures: installed plugin sites, and helpers to run the real CLI."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests import forked_cli

REPO = Path(__file__).resolve().parents[1]
DISTS = REPO / "tests" / "fixtures" / "dists"
PLUGINS = REPO / "plugins"

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
# Under pytest-xdist each worker (and the CLI subprocesses it starts) gets its share of the cores, so
# two workers on two cores do not oversubscribe each other's torch thread pools.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT") or 1)
if _WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // _WORKERS)))


# -- no silent skips in CI ---------------------------------------------------------------------------
# A skip because a simulator, a renderer or a client is missing hides an untested feature. Under
# PLUG_VLA_REQUIRE_ALL=1 (set by .ci/run, after scripts/setup.sh installed all of them) such a skip
# FAILS, naming what is missing. A skip reason counts as "missing environment" when it starts with
# MISSING (use ``missing(...)`` for new skips) or names one of ENVIRONMENT_SKIPS (the existing ones).
MISSING = "missing:"
ENVIRONMENT_SKIPS = (
    "mani_skill",
    "SAPIEN",
    "rendering",
    "libero",
    "openpi",
    "Python 3.11/3.12",
    "Mesa",
)


def missing(what: str) -> str:
    """The reason of a skip caused by a missing simulator / renderer / client (fails in CI)."""
    return f"{MISSING} {what}"


def require_all() -> bool:
    return os.environ.get("PLUG_VLA_REQUIRE_ALL", "") not in ("", "0")


def is_environment_skip(reason: str) -> bool:
    return reason.strip().startswith(MISSING) or any(k in reason for k in ENVIRONMENT_SKIPS)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    outcome = yield
    rep = outcome.get_result()
    if not (rep.skipped and require_all()) or hasattr(rep, "wasxfail"):
        return
    reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
    reason = reason.removeprefix("Skipped: ")
    if is_environment_skip(reason):
        rep.outcome = "failed"
        rep.longrepr = (
            f"PLUG_VLA_REQUIRE_ALL=1: this test would be skipped because something the suite must test is "
            f"missing: {reason} (scripts/setup.sh installs it; see "
            f"docs/TESTING.md, 'No silent skips')"
        )


# -- scheduling under pytest-xdist ------------------------------------------------------------------
# The suite runs as ``pytest -n 2`` with ``--dist loadfile`` (pyproject.toml): a file's tests, and so
# its module fixtures, stay on one worker. The files that take minutes go first, longest first, so
# that neither worker is left finishing one of them alone at the end; the rest keep their order.
SLOW_FIRST = (
    "tests/test_recipes.py",  # every recipe trained 2 steps and run once
    "tests/interop/test_lerobot_rollout.py",
    "tests/interop/test_lerobot_baseline.py",
    "tests/sims/test_libero_protocol.py",
    "tests/test_wheel.py",
    "tests/test_faults.py",
    "tests/backbones/test_vlm_heads.py",
    "tests/heads/test_head_fast.py",
    "tests/test_distributed.py",
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {f: i for i, f in enumerate(SLOW_FIRST)}
    items.sort(key=lambda it: rank.get(it.nodeid.split("::", 1)[0], len(rank)))


def pip_install_target(target: Path, *projects: Path) -> Path:
    """Really install distributions (with their entry points) into ``target`` with pip."""
    target.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--target",
            str(target),
            *map(str, projects),
        ],
        check=True,
        capture_output=True,
    )
    return target


@pytest.fixture(scope="session")
def site_example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example third-party plugin from plugins/, pip-installed into its own site folder."""
    return pip_install_target(tmp_path_factory.mktemp("site_example"), PLUGINS / "plug_vla_example")


@pytest.fixture(scope="session")
def site_broken(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return pip_install_target(
        tmp_path_factory.mktemp("site_broken"),
        PLUGINS / "plug_vla_example",
        DISTS / "broken_plugin",
        DISTS / "good_extra",
    )


@pytest.fixture(scope="session")
def site_dup(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return pip_install_target(
        tmp_path_factory.mktemp("site_dup"), PLUGINS / "plug_vla_example", DISTS / "dup_oft"
    )


def run_cli(
    *args: str,
    site: Path | None = None,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    timeout: float = 900,
    cold: bool = False,
) -> subprocess.CompletedProcess[str]:
    """Run ``plug-vla`` as a user would (a fresh process, optional extra site folder).

    The process is forked from a server that has torch, Lightning and transformers imported
    (tests/forked_cli.py); ``cold=True`` or ``PLUG_VLA_TEST_FORK=0`` starts ``python -m plug_vla.cli``."""
    e = dict(os.environ)
    if site is not None:
        e["PYTHONPATH"] = os.pathsep.join([str(site), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    e.update(env or {})
    if not cold and forked_cli.enabled():
        return forked_cli.run(args, e, cwd or REPO, timeout)
    return subprocess.run(
        [sys.executable, "-m", "plug_vla.cli", *args],
        capture_output=True,
        text=True,
        env=e,
        cwd=str(cwd or REPO),
        timeout=timeout,
    )


def run_py(
    code: str, site: Path | None = None, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    e = dict(os.environ)
    if site is not None:
        e["PYTHONPATH"] = os.pathsep.join([str(site), e.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    e.update(env or {})
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e, timeout=300)


# -- one generated dataset and one trained demo policy per test session ---------------------------

# The trained demo policy that tests share (server parity, eval through the server): the README demo's
# recipe at its own budget on the demo's recording. Training it takes about 20 minutes of a 2-core
# machine, more than half of what the whole suite may spend, so the suite evaluates the draw committed
# in tests/fixtures/demo_policy/ (made by its make_fixture.sh, the same command as below);
# PLUG_VLA_TRAIN_DEMO=1 trains a fresh draw instead (CPU training is not bit-reproducible: docs/EVAL.md,
# "Run-to-run spread"). tests/serve/test_trained_parity.py asks for half of its 12 seeds and a gap to
# the other-instruction control; see docs/TESTING.md. `plug-vla demo` itself runs at a small size in
# tests/cli/test_demo.py.
DEMO_TEST_EPISODES = 300  # the demo's recording: 150 scenes x both instructions, ~3700 frames
DEMO_TEST_STEPS = 1500  # the recipe's own budget
DEMO_POLICY_FIXTURE = REPO / "tests" / "fixtures" / "demo_policy" / "policy"


def _shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the session's expensive fixtures live: one folder for every pytest-xdist worker of the
    run (the workers' common base temp), or ``PLUG_VLA_TEST_CACHE=<dir>`` to reuse them across local
    runs (never set in CI)."""
    root = os.environ.get("PLUG_VLA_TEST_CACHE")
    if root:
        return Path(root)
    base = tmp_path_factory.getbasetemp()
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "shared"


@contextlib.contextmanager
def shared_dir(tmp_path_factory: pytest.TempPathFactory, name: str) -> Iterator[Path]:
    """A fixture folder built once per run: the first worker to ask builds it under a file lock, the
    others wait and reuse it (each builder checks its own completion marker)."""
    from filelock import FileLock

    p = _shared_root(tmp_path_factory) / name
    p.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(p) + ".lock"):
        yield p


def _record(root: Path, episodes: int, seed0: int = 0, paired: bool = False) -> Path:
    """``paired``: every scene once per instruction, as ``plug-vla demo`` records (a policy has to read
    the instruction); otherwise the env picks one instruction per scene."""
    from plug_vla.data.record import record_dataset
    from plug_vla.sims.mujoco.env import MujocoPickEnv

    if not (root / "meta" / "info.json").exists():
        seeds = range(seed0, seed0 + 10 * episodes)
        tasks = None
        if paired:
            seeds, tasks = [s for s in seeds for _ in range(2)], [0, 1]
        record_dataset(
            MujocoPickEnv,
            root=root,
            repo_id="local/demo_pick",
            episodes=episodes,
            seeds=seeds,
            tasks=tasks,
            progress=False,
            overwrite=True,
        )
    return root


@pytest.fixture(scope="session")
def tiny_demo_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A few expert episodes of the MuJoCo demo task, written by lerobot's writer."""
    with shared_dir(tmp_path_factory, "tiny_demo_dataset") as root:
        return _record(root, episodes=8)  # ~85 frames


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    with shared_dir(tmp_path_factory, "demo_dataset") as root:
        return _record(root, episodes=DEMO_TEST_EPISODES, paired=True)


@pytest.fixture(scope="session")
def demo_policy_dir(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo recipe's trained policy directory: a copy of the committed draw (tests may write beside
    it), or with PLUG_VLA_TRAIN_DEMO=1 one trained in this session through the real CLI."""
    if os.environ.get("PLUG_VLA_TRAIN_DEMO", "") in ("", "0"):
        dst = tmp_path_factory.mktemp("demo_policy") / "policy"
        shutil.copytree(DEMO_POLICY_FIXTURE, dst)
        return dst
    demo_dataset = request.getfixturevalue("demo_dataset")
    with shared_dir(tmp_path_factory, "demo_run") as run:
        policy = run / "policy"
        if not (policy / "manifest.json").exists():
            r = run_cli(*demo_train_args(demo_dataset, run), timeout=3600)
            assert r.returncode == 0, r.stderr[-4000:]
    return policy


def demo_train_args(dataset: Path, run: Path) -> list[str]:
    """``plug-vla train`` as tests/fixtures/demo_policy/make_fixture.sh runs it."""
    return [
        "train",
        "demo/pick",
        f"++data.datasets=[{{root: '{dataset}', repo_id: local/demo_pick}}]",
        f"++run.dir='{run}'",
        f"trainer.max_steps={DEMO_TEST_STEPS}",
        "trainer.enable_progress_bar=false",
    ]


@pytest.fixture(scope="session")
def tiny_policy_dir(tmp_path_factory: pytest.TempPathFactory, tiny_demo_dataset: Path) -> Path:
    """A 2-step policy (tiny backbone) through the real CLI: for plumbing tests, not for success."""
    with shared_dir(tmp_path_factory, "tiny_run") as run:
        if not (run / "policy" / "manifest.json").exists():
            r = run_cli(
                "train",
                "demo/pick",
                f"++data.datasets=[{{root: '{tiny_demo_dataset}', repo_id: local/demo_pick}}]",
                f"++run.dir='{run}'",
                "trainer.max_steps=2",
                "backbone.preset=tiny",
                "trainer.enable_progress_bar=false",
            )
            assert r.returncode == 0, r.stderr[-4000:]
    return run / "policy"


@pytest.fixture(scope="session")
def libero_expert_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One scripted-expert episode of LIBERO-Goal "put the bowl on the plate" (task 8) with 32 px
    cameras, in libero_franka's schema, written by lerobot's writer (about 90 frames)."""
    pytest.importorskip("libero", reason="libero not installed (.[sims])")
    from functools import partial

    from plug_vla.data.record import record_dataset
    from plug_vla.sims.libero import LiberoEnv, LiberoEnvConfig

    with shared_dir(tmp_path_factory, "libero_expert_dataset") as root:
        if not (root / "meta" / "info.json").exists():
            env = partial(LiberoEnv, LiberoEnvConfig(suite="libero_goal", task_ids=[8], image_size=32))
            record_dataset(
                env,
                root=root,
                repo_id="local/libero_goal_expert",
                episodes=1,
                seeds=range(0, 5),
                tasks=[8],
                progress=False,
                overwrite=True,
            )
    return root

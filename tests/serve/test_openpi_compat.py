"""``plug-vla serve`` as a real subprocess, driven by openpi-client's own code and by RemotePolicy.

openpi-client (PyPI) pins numpy < 2, so it lives in a venv of its own (see conftest.openpi_python) and
runs as a subprocess script: it cannot import plug_vla, so every byte it exchanges is openpi's codec.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from plug_vla.serve.protocol import ALLOWED_DTYPES, packb, unpackb
from tests.conftest import run_cli
from tests.serve.conftest import ServeProcess, make_obs, run_openpi

PROMPT = "pick up the red cube"

OPENPI_SESSION = r"""
import sys
import msgpack
import numpy as np
from openpi_client import msgpack_numpy, websocket_client_policy

url, obs_path, out_path = sys.argv[1:4]
client = websocket_client_policy.WebsocketClientPolicy(host=url)
meta = client.get_server_metadata()
print("META", meta["embodiment"], meta["horizon"], meta["action_dim"], meta["error_format"])
with np.load(obs_path, allow_pickle=False) as f:
    obs = {k: f[k] for k in f.files}
obs["prompt"] = "pick up the red cube"
out = client.infer(obs)
print("ACTIONS_SHAPE", tuple(out["actions"].shape), out["actions"].dtype, sorted(out["server_timing"]))
np.save(out_path, out["actions"], allow_pickle=False)

# a request openpi's own server would die on: a text error comes back, openpi's client raises it ...
cam = meta["camera_keys"][0]
bad = dict(obs)
del bad[cam]
try:
    client.infer(bad)
    print("NO_ERROR")
except RuntimeError as e:
    print("ERROR", str(e).splitlines()[-1])
# ... an object-dtype array (openpi's packer refuses to make one, so build the frame by hand) ...
evil = msgpack.packb({"prompt": "x", cam: {b"__ndarray__": True, b"data": b"\x80\x04N.", b"dtype": "|O",
                      b"shape": [1]}}, use_bin_type=True)
client._ws.send(evil)
reply = client._ws.recv()
print("EVIL", type(reply).__name__, reply.splitlines()[-1] if isinstance(reply, str) else reply)
# ... and the same connection keeps serving, also under openpi-style key aliases
again = client.infer(obs)
print("AGAIN_EQUAL", bool(np.array_equal(again["actions"], out["actions"])))
aliased = {("observation/" + n): obs[k] for n, k in zip(meta["camera_names"], meta["camera_keys"])}
aliased["observation/state"] = obs[meta["state_keys"][0]]
aliased["prompt"] = "pick up the red cube"
print("ALIAS_EQUAL", bool(np.allclose(client.infer(aliased)["actions"], out["actions"], atol=1e-6)))
"""

OPENPI_CODEC = r"""
import sys
import numpy as np
from openpi_client import msgpack_numpy

ours_path, theirs_path = sys.argv[1:3]
dtypes = sys.argv[3].split(",")
arrays = {d: (np.arange(12) % 2).astype(d).reshape(3, 4) if d == "|b1" else np.arange(12).astype(d).reshape(3, 4)
          for d in dtypes}
arrays["scalar_f4"] = np.float32(2.5)
arrays["scalar_i8"] = np.int64(-7)
arrays["empty"] = np.zeros((0, 3), np.float32)
with open(theirs_path, "wb") as f:
    f.write(msgpack_numpy.packb(arrays))
with open(ours_path, "rb") as f:
    ours = msgpack_numpy.unpackb(f.read())
ok = all(np.array_equal(ours[d], np.arange(12).astype(d).reshape(3, 4)) for d in dtypes if d != "|b1")
print("OURS_DECODED_BY_OPENPI", ok, ours["s"], type(ours["s"]).__name__)
"""


def test_openpi_websocket_client_against_plug_vla_serve(
    serve_process: ServeProcess, openpi_python: Path, served_policy_dir: Path, tmp_path: Path
) -> None:
    from plug_vla.compose.policy import VLAPolicy

    local = VLAPolicy.from_dir(served_policy_dir)
    obs = make_obs(local.embodiment, np.random.default_rng(11))
    np.savez(tmp_path / "obs.npz", **obs)
    r = run_openpi(
        openpi_python,
        OPENPI_SESSION,
        serve_process.url,
        str(tmp_path / "obs.npz"),
        str(tmp_path / "actions.npy"),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    h, d = local.head.horizon, local.embodiment.raw_action_dim
    assert f"META {local.embodiment.selected.name} {h} {d} text" in out
    assert f"ACTIONS_SHAPE ({h}, {d}) float32 ['decode_ms', 'infer_ms']" in out
    assert "ERROR plug_vla server error [missing_key]" in out
    assert "EVIL str plug_vla server error [bad_dtype]" in out and "pickle" in out
    assert "AGAIN_EQUAL True" in out and "ALIAS_EQUAL True" in out
    served = np.load(tmp_path / "actions.npy", allow_pickle=False)
    np.testing.assert_allclose(served, local.predict_action(obs, PROMPT), atol=1e-6, rtol=0)
    assert serve_process.proc.poll() is None  # the server survived all of it
    assert serve_process.host == "127.0.0.1"  # started without --host: bound to loopback only
    assert any("req" in line and "infer" in line for line in serve_process.lines)  # per-request timing log


def test_codec_interop_with_openpi_msgpack_numpy(openpi_python: Path, tmp_path: Path) -> None:
    dtypes = [np.dtype(f"{k}{n}").str if k != "b" else "|b1" for k, n in ALLOWED_DTYPES]
    ours = {d: np.arange(12).astype(d).reshape(3, 4) for d in dtypes if d != "|b1"}
    (tmp_path / "ours.msgpack").write_bytes(packb({**ours, "s": np.int16(5)}))
    r = run_openpi(
        openpi_python,
        OPENPI_CODEC,
        str(tmp_path / "ours.msgpack"),
        str(tmp_path / "theirs.msgpack"),
        ",".join(dtypes),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "OURS_DECODED_BY_OPENPI True 5 int16" in r.stdout
    theirs = unpackb((tmp_path / "theirs.msgpack").read_bytes())
    for d in dtypes:
        want = (np.arange(12) % 2).astype(d) if d == "|b1" else np.arange(12).astype(d)
        np.testing.assert_array_equal(theirs[d], want.reshape(3, 4))
        assert theirs[d].dtype == np.dtype(d)
    assert theirs["scalar_f4"] == np.float32(2.5) and theirs["scalar_i8"] == np.int64(-7)
    assert theirs["empty"].shape == (0, 3)


# -- parity: the same policy through the server and in process ------------------------------------


@pytest.fixture(scope="module")
def local_policy(served_policy_dir: Path) -> Any:
    import torch

    from plug_vla.compose.policy import VLAPolicy

    torch.set_num_threads(1)
    return VLAPolicy.from_dir(served_policy_dir)


def test_parity_per_observation(serve_process: ServeProcess, local_policy: Any) -> None:
    from plug_vla.serve.client import RemotePolicy

    rng = np.random.default_rng(5)
    with RemotePolicy(
        serve_process.url, embodiment=local_policy.embodiment, horizon=local_policy.head.horizon
    ) as remote:
        for i in range(6):
            obs = make_obs(local_policy.embodiment, rng)
            prompt = ["pick up the red cube", "pick up the blue cube", "lift the green block"][i % 3]
            got = remote.predict_action(obs, prompt)
            want = local_policy.predict_action(obs, prompt)
            assert (
                got.shape == want.shape == (local_policy.head.horizon, local_policy.embodiment.raw_action_dim)
            )
            np.testing.assert_allclose(got, want, atol=1e-6, rtol=0)
            assert remote.last_timing["infer_ms"] > 0


def _sim_node(policy: Any) -> dict[str, Any]:
    size = int(policy.embodiment.cameras()[0].shape[1])
    return {"name": "mujoco", "image_size": size, "max_steps": 12}


def test_parity_per_step_in_closed_loop(serve_process: ServeProcess, local_policy: Any) -> None:
    """PolicyActor (unchanged) drives the server exactly as it drives the in-process policy, step by step."""
    from plug_vla.evaluation.evaluate import PolicyActor, make_sim, run_episode
    from plug_vla.serve.client import RemotePolicy

    class Recording(PolicyActor):
        def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
            a = super().act(env, obs)
            self.steps.append(a.copy())
            return a

    runs = []
    remote = RemotePolicy(
        serve_process.url, embodiment=local_policy.embodiment, horizon=local_policy.head.horizon
    )
    for policy in (local_policy, remote):
        env = make_sim(_sim_node(local_policy))
        try:
            actor = Recording(policy, replan_every=2)
            actor.steps = []
            rec = run_episode(env, actor, seed=42, task=0)
        finally:
            env.close()
        runs.append((rec, np.stack(actor.steps)))
    remote.close()
    (rec_l, steps_l), (rec_r, steps_r) = runs
    assert steps_l.shape == steps_r.shape and len(steps_l) == rec_l.steps == rec_r.steps
    np.testing.assert_allclose(steps_r, steps_l, atol=1e-6, rtol=0)


def test_plug_vla_eval_with_server(
    serve_process: ServeProcess, served_policy_dir: Path, local_policy: Any, tmp_path: Path
) -> None:
    """``plug-vla eval <dir> --server`` runs a full MuJoCo episode (to success or the step cap) through the
    server; tests/serve/test_trained_parity.py does the same with the trained demo policy."""
    from plug_vla.sims.mujoco.env import MujocoPickEnvConfig

    size = int(local_policy.embodiment.cameras()[0].shape[1])
    before = sum("req" in line and " ok:" in line for line in serve_process.lines)
    r = run_cli(
        "eval",
        str(served_policy_dir),
        "sim=mujoco",
        f"sim.image_size={size}",
        "episodes=1",
        "video=false",
        f"out={tmp_path / 'eval'}",
        "--server",
        serve_process.url,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert (tmp_path / "eval" / "summary.json").exists()
    (ep,) = (tmp_path / "eval" / "episodes").glob("*.json")
    rec = json.loads(ep.read_text())
    # a full episode, ended by the env: success, a wrong-cube lift, or the step cap
    assert 0 < rec["steps"] <= MujocoPickEnvConfig().max_steps, rec
    chunks = -(-rec["steps"] // local_policy.head.horizon)
    deadline = time.monotonic() + 10  # the server's log lines arrive through a pipe
    while sum("req" in line and " ok:" in line for line in serve_process.lines) - before < chunks:
        assert time.monotonic() < deadline, "the episode's chunks did not all come from the server"
        time.sleep(0.2)

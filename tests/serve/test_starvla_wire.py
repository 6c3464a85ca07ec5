"""``plug-vla serve`` answers StarVLA's own message format, driven by a client that speaks exactly it.

The client below re-implements what StarVLA's LIBERO client sends (starVLA 3422b9f:
``deployment/model_server/tools/msgpack_numpy.py`` and ``websocket_policy_client.py``,
``examples/LIBERO/eval_files/model2libero_interface.py``): msgpack with ``default=pack_array`` (bytes
marker keys, ``dtype.str``, the shape as a tuple), a websockets sync connection without compression,
the metadata frame read first, requests ``{"examples": [...], "unnorm_key", "do_sample", "use_ddim",
"num_ddim_steps"}``, replies decoded with ``object_hook=unpack_array``. The policy is a real tiny
registry-built one (timm tiny + oft tiny on a state-free ``libero_franka`` at 32 px); the expected
actions come from its in-process ``predict_action`` on the simulator-orientation frames, so the test
also pins how the server turns StarVLA's upright frames around.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import websockets.sync.client

from tests.serve.conftest import synthetic_stats

H = 4  # the tiny policy's chunk
PX = 32


# -- StarVLA's msgpack_numpy, as its client and server use it -----------------------------------------
def pack_array(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


Packer = functools.partial(msgpack.Packer, default=pack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=unpack_array)


class StarVLAClient:
    """StarVLA's ``WebsocketClientPolicy``: connect, read the metadata frame, one request per call."""

    def __init__(self, url: str) -> None:
        self._packer = Packer()
        self._ws = websockets.sync.client.connect(
            url, compression=None, max_size=None, open_timeout=150, ping_interval=None, ping_timeout=60
        )
        self.metadata = unpackb(self._ws.recv())

    def predict_action(self, query_info: dict) -> dict:
        self._ws.send(self._packer.pack(query_info))
        response = self._ws.recv()
        if isinstance(response, str):
            raise RuntimeError(f"Error in inference server:\n{response}")
        return unpackb(response)

    def send_raw(self, frame: bytes) -> dict:
        self._ws.send(frame)
        response = self._ws.recv()
        assert not isinstance(response, str), response
        return unpackb(response)

    def close(self) -> None:
        self._ws.close()


def libero_request(examples: list[dict]) -> dict:
    """The request StarVLA's LIBERO ModelClient.step builds."""
    return {
        "examples": examples,
        "unnorm_key": None,
        "do_sample": False,
        "use_ddim": True,
        "num_ddim_steps": 10,
    }


# -- the served policy ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def starvla_policy(tmp_path_factory: pytest.TempPathFactory) -> Any:
    import torch

    from plug_vla.compose.build import build_policy

    torch.manual_seed(0)
    stats = synthetic_stats(8, 7)
    del stats["observation.state"]  # the policy reads no state (StarVLA's client sends none)
    recipe = {
        "backbone": {"name": "timm", "preset": "tiny"},
        "head": {"name": "oft", "preset": "tiny", "horizon": H},
        "embodiment": {
            "name": "libero_franka",
            "state_key": None,
            "gripper_convention": "open_1_close_0",
            "image_shapes": {"image": [3, PX, PX], "wrist_image": [3, PX, PX]},
        },
    }
    policy = build_policy(recipe, stats=stats)
    policy.eval()
    return policy


@pytest.fixture(scope="module")
def server(starvla_policy: Any) -> Iterator[Any]:
    from plug_vla.serve.server import PolicyServer, ServerConfig

    srv = PolicyServer(
        starvla_policy, ServerConfig(port=0, ckpt_path="/runs/er15/policy", log_requests=False)
    )
    with srv.start_in_thread() as t:
        yield t


@pytest.fixture()
def client(server: Any) -> Iterator[StarVLAClient]:
    c = StarVLAClient(server.url)
    yield c
    c.close()


def _example(rng: np.random.Generator, lang: str) -> dict:
    agent, wrist = (rng.integers(0, 256, (PX, PX, 3), dtype=np.uint8) for _ in range(2))
    return {"image": [agent, wrist], "lang": lang}


def _in_process(policy: Any, example: dict) -> np.ndarray:
    """The policy's chunk for the upright frames StarVLA sends, as a simulator would hand them over."""
    agent, wrist = example["image"]
    obs = {
        "observation.images.image": np.ascontiguousarray(agent[::-1, ::-1]),
        "observation.images.wrist_image": np.ascontiguousarray(wrist[::-1, ::-1]),
    }
    return policy.predict_action(obs, example["lang"])


def test_metadata_has_starvla_handshake_keys(client: StarVLAClient) -> None:
    m = client.metadata
    for k in ("env", "ckpt_path", "action_chunk_size", "available_unnorm_keys", "default_unnorm_key"):
        assert k in m, k
    assert m["action_chunk_size"] == H  # what StarVLA's LIBERO client schedules its requests by
    assert m["available_unnorm_keys"] == ["libero_franka"] and m["default_unnorm_key"] == "libero_franka"
    assert m["ckpt_path"] == "/runs/er15/policy"
    assert m["state_keys"] == []  # nothing to send
    assert "action_keys" in m


def test_batch_of_two_examples(client: StarVLAClient, starvla_policy: Any) -> None:
    rng = np.random.default_rng(0)
    exs = [_example(rng, "put the bowl on the plate"), _example(rng, "open the middle drawer")]
    out = client.predict_action(libero_request(exs))
    assert out["status"] == "ok" and out["ok"] is True and out["type"] == "inference_result"
    assert out["request_id"] == "default"
    acts = out["data"]["actions"]
    assert acts.shape == (2, H, 7) and acts.dtype == np.float32
    for b, ex in enumerate(exs):
        np.testing.assert_allclose(acts[b], _in_process(starvla_policy, ex), rtol=0, atol=1e-6)
    # the frames are upright on the wire: served as they are, the policy would see them upside down
    agent, wrist = exs[0]["image"]
    unturned = starvla_policy.predict_action(
        {"observation.images.image": agent, "observation.images.wrist_image": wrist}, exs[0]["lang"]
    )
    assert np.abs(unturned - acts[0]).max() > 1e-4


def test_wrapped_infer_and_ping(client: StarVLAClient, starvla_policy: Any) -> None:
    rng = np.random.default_rng(1)
    ex = _example(rng, "turn on the stove")
    out = client.predict_action({"type": "infer", "request_id": "r-17", "payload": libero_request([ex])})
    assert out["ok"] is True and out["request_id"] == "r-17" and out["data"]["actions"].shape == (1, H, 7)
    np.testing.assert_allclose(out["data"]["actions"][0], _in_process(starvla_policy, ex), rtol=0, atol=1e-6)
    assert client.predict_action({"type": "ping", "request_id": "p1"}) == {
        "status": "ok",
        "ok": True,
        "type": "ping",
        "request_id": "p1",
    }


def _object_frame() -> bytes:
    """A frame claiming an object array (StarVLA's own decoder would hand it to numpy as is)."""
    arr = {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": (1,)}
    return msgpack.packb({"examples": [{"image": [arr, arr], "lang": "x"}]}, use_bin_type=True)


BAD: list[tuple[str, Any, str]] = [
    ("int16 image", lambda ex: {**ex, "image": [ex["image"][0].astype(np.int16), ex["image"][1]]}, "dtype"),
    ("one image", lambda ex: {**ex, "image": ex["image"][:1]}, "2 images"),
    # another (H, W) is resized to the policy's (openpi's 224 px clients); another channel count is refused
    (
        "four channels",
        lambda ex: {**ex, "image": [np.zeros((224, 224, 4), np.uint8), ex["image"][1]]},
        "shape",
    ),
    ("no lang", lambda ex: {"image": ex["image"]}, "lang"),
]


@pytest.mark.parametrize("name,mutate,words", BAD, ids=[b[0] for b in BAD])
def test_malformed_requests_get_the_error_form(
    client: StarVLAClient, name: str, mutate: Any, words: str
) -> None:
    rng = np.random.default_rng(2)
    ex = _example(rng, "put the bowl on the plate")
    out = client.predict_action(
        {"type": "infer", "request_id": "bad-1", "payload": libero_request([mutate(ex)])}
    )
    assert out["status"] == "error" and out["ok"] is False and out["type"] == "inference_result"
    assert out["request_id"] == "bad-1" and words in out["error"]["message"], out
    assert "data" not in out
    ok = client.predict_action(libero_request([ex]))  # the connection keeps serving
    assert ok["ok"] is True and ok["data"]["actions"].shape == (1, H, 7)


def test_bad_frames_unknown_type_and_unnorm_key(client: StarVLAClient) -> None:
    rng = np.random.default_rng(3)
    ex = _example(rng, "put the bowl on the plate")
    assert client.predict_action(libero_request([ex]))["ok"] is True  # this connection speaks StarVLA
    out = client.predict_action({"type": "reset_everything", "request_id": "u"})
    assert (
        out["status"] == "error"
        and out["type"] == "unknown"
        and "reset_everything" in out["error"]["message"]
    )
    out = client.predict_action({**libero_request([ex]), "unnorm_key": "bridge"})
    assert (
        out["ok"] is False
        and "bridge" in out["error"]["message"]
        and "libero_franka" in out["error"]["message"]
    )
    for frame in (_object_frame(), b"\xc1 not msgpack"):
        out = client.send_raw(frame)
        assert out["status"] == "error" and out["ok"] is False and out["error"]["message"], out
    assert client.predict_action(libero_request([ex]))["ok"] is True


def test_wire_starvla_metadata_names(starvla_policy: Any) -> None:
    from plug_vla.serve.server import PolicyServer, ServerConfig

    srv = PolicyServer(starvla_policy, ServerConfig(port=0, wire="starvla", log_requests=False))
    with srv.start_in_thread() as t:
        c = StarVLAClient(t.url)
        try:
            assert c.metadata["action_keys"] == ["action[0:6]", "action[6:7]"]
            assert c.metadata["state_keys"] == []
            rng = np.random.default_rng(4)
            assert c.predict_action(libero_request([_example(rng, "x")]))["ok"] is True
        finally:
            c.close()


def test_openpi_request_still_served_on_auto(server: Any, starvla_policy: Any) -> None:
    """The same port still answers an openpi-style observation (dataset keys + prompt)."""
    from plug_vla.serve.protocol import packb

    rng = np.random.default_rng(5)
    obs = {
        "observation.images.image": rng.integers(0, 256, (PX, PX, 3), dtype=np.uint8),
        "observation.images.wrist_image": rng.integers(0, 256, (PX, PX, 3), dtype=np.uint8),
        "prompt": "put the bowl on the plate",
    }
    fresh = StarVLAClient(server.url)
    try:
        out = fresh.send_raw(packb(obs))
        np.testing.assert_allclose(
            out["actions"], starvla_policy.predict_action(obs, obs["prompt"]), atol=1e-6
        )
    finally:
        fresh.close()


def test_policy_dir_round_trip_keeps_state_free(starvla_policy: Any, tmp_path: Path) -> None:
    """A state-free policy directory loads back (schema check) and still reads no state."""
    from plug_vla.compose.policy import VLAPolicy

    p = VLAPolicy.from_dir(starvla_policy.save_policy_dir(tmp_path / "p"))
    assert p.embodiment.model_state_dim == 0 and p.embodiment.config.gripper_convention == "open_1_close_0"

"""The policy server over real websockets: every bad request is answered and the connection keeps serving."""

from __future__ import annotations

import http.client
import pickle
import threading
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
import torch
import websockets
from websockets.sync.client import ClientConnection

from plug_vla.serve.client import RemoteError, RemotePolicy, open_websocket
from plug_vla.serve.protocol import Limits, packb, unpackb
from plug_vla.serve.server import ERROR_HEADER, PolicyServer, ServerConfig, ServerThread, resolve_aliases
from tests.serve.conftest import WrappedPolicy, make_obs

PROMPT = "pick up the red cube"
FRONT, WRIST, STATE = "observation.images.front", "observation.images.wrist", "observation.state"
MAX_FRAME = 256 * 1024
HARD_MAX = 1024 * 1024


def _server(policy: Any, **kw: Any) -> ServerThread:
    cfg = ServerConfig(
        port=0, limits=Limits(max_frame_bytes=MAX_FRAME), hard_max_frame_bytes=HARD_MAX, torch_threads=1, **kw
    )
    return PolicyServer(policy, cfg).start_in_thread()


@pytest.fixture(scope="module")
def server(tiny_policy: Any) -> Iterator[ServerThread]:
    srv = _server(tiny_policy)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def obs(tiny_policy: Any) -> dict[str, np.ndarray]:
    return make_obs(tiny_policy.embodiment, np.random.default_rng(3))


class Conn:
    """A raw websocket client: reads the metadata frame, then one reply per frame sent."""

    def __init__(
        self, url: str, errors: str | None = "msgpack", headers: dict[str, str] | None = None
    ) -> None:
        h = dict(headers or {})
        if errors:
            h[ERROR_HEADER] = errors
        self.ws: ClientConnection = open_websocket(url, additional_headers=h, max_size=None, open_timeout=20)
        self.meta = unpackb(self.ws.recv(timeout=20))

    def ask(self, frame: bytes | str) -> Any:
        self.ws.send(frame)
        reply = self.ws.recv(timeout=60)
        return reply if isinstance(reply, str) else unpackb(reply)

    def close(self) -> None:
        self.ws.close()


def good_frame(obs: dict[str, np.ndarray], prompt: str = PROMPT) -> bytes:
    return packb({**obs, "prompt": prompt})


def openpi_array(data: bytes, dtype: str, shape: list[int]) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def raw_frame(obs: dict[str, np.ndarray], **replace: Any) -> bytes:
    """A request with some values replaced by hand-made (possibly hostile) msgpack values."""
    plain = msgpack.unpackb(good_frame(obs), raw=False)
    plain.update(replace)
    return msgpack.packb(plain, use_bin_type=True)


def without(obs: dict[str, np.ndarray], *keys: str) -> dict[str, np.ndarray]:
    return {k: v for k, v in obs.items() if k not in keys}


# name -> (frame builder, expected error type, expected key)
BAD: dict[str, tuple[Any, str, str | None]] = {
    "undecodable": (lambda o: b"\xc1\x00 not msgpack", "undecodable", None),
    "truncated": (lambda o: good_frame(o)[:-7], "undecodable", None),
    "root_not_a_map": (lambda o: packb([1, 2, 3]), "bad_root", None),
    "object_dtype": (lambda o: raw_frame(o, **{FRONT: openpi_array(pickle.dumps([1]), "|O", [1])}), "bad_dtype", FRONT),
    "void_dtype": (lambda o: raw_frame(o, **{FRONT: openpi_array(bytes(8), "|V8", [1])}), "bad_dtype", FRONT),
    "complex_dtype": (lambda o: raw_frame(o, **{STATE: openpi_array(bytes(80), "<c8", [10])}), "bad_dtype", STATE),
    "shape_buffer_mismatch": (lambda o: raw_frame(o, **{STATE: openpi_array(bytes(36), "<f4", [10])}),
                              "shape_mismatch", STATE),
    "missing_camera": (lambda o: good_frame(without(o, WRIST)), "missing_key", WRIST),
    "missing_state": (lambda o: good_frame(without(o, STATE)), "missing_key", STATE),
    "missing_prompt": (lambda o: packb(o), "missing_key", "prompt"),
    # another (H, W) is resized (test_images_of_another_size_are_resized...); another channel count is not
    "wrong_image_channels": (lambda o: good_frame({**o, FRONT: np.zeros((224, 224, 4), np.uint8)}), "bad_shape", FRONT),
    "grayscale_image": (lambda o: good_frame({**o, WRIST: np.zeros((224, 224), np.uint8)}), "bad_shape", WRIST),
    "wrong_image_dtype": (lambda o: good_frame({**o, FRONT: np.zeros((32, 32, 3), np.int32)}), "bad_dtype", FRONT),
    "float_image_0_255": (lambda o: good_frame({**o, FRONT: o[FRONT].astype(np.float32)}), "bad_value", FRONT),
    "short_state": (lambda o: good_frame({**o, STATE: np.zeros(5, np.float32)}), "bad_shape", STATE),
    "nan_state": (lambda o: good_frame({**o, STATE: np.full(10, np.nan, np.float32)}), "bad_value", STATE),
    "prompt_not_text": (lambda o: packb({**o, "prompt": 7}), "bad_prompt", "prompt"),
    "duplicate_alias": (lambda o: good_frame({**o, "observation/front": o[FRONT]}), "duplicate_key", FRONT),
    "ext_type": (lambda o: raw_frame(o, extra=msgpack.ExtType(3, b"x")), "unsupported_type", "extra"),
    "oversized_frame": (lambda o: packb({**o, "prompt": PROMPT, "pad": bytes(MAX_FRAME + 10)}), "frame_too_large", None),
    "text_frame": (lambda o: '{"prompt": "pick"}', "text_frame", None),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD))
def test_bad_request_then_good_request_on_the_same_connection(
    server: ServerThread, obs: dict, case: str
) -> None:
    build, kind, key = BAD[case]
    c = Conn(server.url)
    try:
        err = c.ask(build(obs))
        assert isinstance(err, dict) and err["ok"] is False and err["status"] == "error", err
        assert err["error"]["type"] == kind, err
        assert err["error"]["key"] == key, err
        assert err["error"]["message"]
        ok = c.ask(good_frame(obs))
        assert ok["actions"].shape == (4, 4) and ok["actions"].dtype == np.float32
        assert ok["server_timing"]["infer_ms"] > 0
    finally:
        c.close()


@pytest.mark.parametrize("case", ["object_dtype", "missing_camera", "text_frame"])
def test_text_error_replies_by_default(server: ServerThread, obs: dict, case: str) -> None:
    """Without asking for msgpack errors a client (openpi's) gets a text frame, which it raises on."""
    build, kind, key = BAD[case]
    c = Conn(server.url, errors=None)
    try:
        assert c.meta["error_format"] == "text"
        err = c.ask(build(obs))
        assert isinstance(err, str) and err.startswith(f"plug_vla server error [{kind}]"), err
        if key:
            assert key in err
        assert c.ask(good_frame(obs))["actions"].shape == (4, 4)
    finally:
        c.close()


def test_error_format_by_query_string(server: ServerThread, obs: dict) -> None:
    c = Conn(server.url + "/?errors=msgpack", errors=None)
    try:
        assert c.meta["error_format"] == "msgpack"
        assert c.ask(b"\xc1")["error"]["type"] == "undecodable"
    finally:
        c.close()


def test_frame_above_the_hard_limit_closes_only_that_connection(server: ServerThread, obs: dict) -> None:
    c = Conn(server.url)
    c.ws.send(bytes(HARD_MAX + 1024))
    with pytest.raises(websockets.ConnectionClosed) as e:
        c.ws.recv(timeout=20)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big
    c2 = Conn(server.url)
    try:
        assert c2.ask(good_frame(obs))["actions"].shape == (4, 4)
    finally:
        c2.close()


def test_many_bad_requests_in_a_row_then_good(server: ServerThread, obs: dict) -> None:
    c = Conn(server.url)
    try:
        for case in BAD:
            assert "error" in _as_dict(c.ask(BAD[case][0](obs)))
        assert c.ask(good_frame(obs))["actions"].shape == (4, 4)
    finally:
        c.close()


def _as_dict(reply: Any) -> dict:
    return reply if isinstance(reply, dict) else {"error": reply}


def test_metadata_frame(server: ServerThread, tiny_policy: Any) -> None:
    c = Conn(server.url)
    c.close()
    m, emb = c.meta, tiny_policy.embodiment
    assert m["server"] == "plug_vla" and m["embodiment"] == "demo_arm"
    assert m["horizon"] == m["chunk_size"] == tiny_policy.head.horizon == 4
    assert m["action_dim"] == emb.raw_action_dim == 4
    assert m["camera_keys"] == [FRONT, WRIST] and m["camera_names"] == ["front", "wrist"]
    assert m["image_shapes"] == {FRONT: [3, 32, 32], WRIST: [3, 32, 32]}
    assert m["state_keys"] == [STATE] and m["state_dims"] == {STATE: 10}
    assert m["normalization_keys"] == sorted(emb.stats)
    assert m["aliases"]["observation/front"] == FRONT and m["aliases"]["observation/state"] == STATE
    assert m["prompt_key"] == "prompt" and m["max_frame_bytes"] == MAX_FRAME and m["safety_filter"] is False


def test_healthz(server: ServerThread) -> None:
    h = http.client.HTTPConnection(server.server.host, server.server.port, timeout=10)
    h.request("GET", "/healthz")
    r = h.getresponse()
    assert r.status == 200 and r.read() == b"OK\n"
    h.close()


def test_aliases_and_nested_keys_give_the_same_actions(
    server: ServerThread, obs: dict, tiny_policy: Any
) -> None:
    want = tiny_policy.predict_action(obs, PROMPT)
    c = Conn(server.url)
    try:
        openpi_style = {
            "observation/front": obs[FRONT],
            "observation/wrist": obs[WRIST],
            "observation/state": obs[STATE],
            "prompt": PROMPT,
        }
        nested = {"images": {"front": obs[FRONT], "wrist": obs[WRIST]}, "state": obs[STATE], "prompt": PROMPT}
        chw = {
            FRONT: obs[FRONT].transpose(2, 0, 1).copy(),
            WRIST: obs[WRIST].transpose(2, 0, 1).copy(),
            STATE: obs[STATE].tolist(),
            "task": PROMPT,
        }  # CHW images, list state, LeRobot's task key
        for req in (openpi_style, nested, chw):
            np.testing.assert_allclose(c.ask(packb(req))["actions"], want, atol=1e-6)
    finally:
        c.close()


def test_resolve_aliases_follow_the_embodiment_declaration() -> None:
    from plug_vla.core.config import ConfigError
    from plug_vla.core.registry import EMBODIMENTS

    cls = EMBODIMENTS.get("libero_franka")
    emb = cls(cls.Config())
    a = resolve_aliases(emb, "libero_franka")
    assert a["observation/image"] == "observation.images.image"
    assert a["observation/wrist_image"] == "observation.images.wrist_image"
    assert a["observation/state"] == "observation.state"
    renamed = cls(cls.Config(wrist_key="observation.images.image2"))
    assert resolve_aliases(renamed, "libero_franka")["observation/wrist_image"] == "observation.images.image2"
    custom = resolve_aliases(emb, "libero_franka", {"agentview": "observation.images.image"}, defaults=False)
    assert custom == {"agentview": "observation.images.image"}
    with pytest.raises(ConfigError, match="not a camera or state key"):
        resolve_aliases(emb, "libero_franka", {"x": "observation.images.nope"})


def test_custom_aliases_only(tiny_policy: Any, obs: dict) -> None:
    srv = _server(tiny_policy, aliases={"cam0": FRONT, "cam1": WRIST}, default_aliases=False)
    c = Conn(srv.url)
    try:
        assert c.meta["aliases"] == {"cam0": FRONT, "cam1": WRIST}
        ok = c.ask(packb({"cam0": obs[FRONT], "cam1": obs[WRIST], STATE: obs[STATE], "prompt": PROMPT}))
        assert ok["actions"].shape == (4, 4)
        err = c.ask(
            packb({"observation/front": obs[FRONT], "cam1": obs[WRIST], STATE: obs[STATE], "prompt": "x"})
        )
        assert err["error"]["type"] == "missing_key" and "'cam0'" in err["error"]["message"]
    finally:
        c.close()
        srv.stop()


def test_api_key(tiny_policy: Any, obs: dict) -> None:
    srv = _server(tiny_policy, api_key="s3cret")
    try:
        for headers in (None, {"Authorization": "Api-Key wrong"}, {"Authorization": "Bearer s3cret"}):
            with pytest.raises(websockets.InvalidStatus) as e:
                Conn(srv.url, headers=headers)
            assert e.value.response.status_code == 401
        with pytest.raises(websockets.InvalidStatus):
            RemotePolicy(srv.url)
        c = Conn(srv.url, headers={"Authorization": "Api-Key s3cret"})
        assert c.ask(good_frame(obs))["actions"].shape == (4, 4)
        c.close()
        with RemotePolicy(srv.url, api_key="s3cret") as r:
            assert r.predict_action(obs, PROMPT).shape == (4, 4)
        h = http.client.HTTPConnection(srv.server.host, srv.server.port, timeout=10)
        h.request("GET", "/healthz")  # the liveness probe needs no key
        assert h.getresponse().status == 200
        h.close()
    finally:
        srv.stop()


class _Flaky(WrappedPolicy):
    """The tiny policy, except that the prompt 'explode' raises inside inference."""

    def predict_action(self, raw: dict, prompt: str) -> np.ndarray:
        if prompt == "explode":
            raise RuntimeError("CUDA out of memory (simulated)")
        return self.policy.predict_action(raw, prompt)


def test_inference_failure_is_reported_and_serving_goes_on(tiny_policy: Any, obs: dict) -> None:
    srv = PolicyServer(_Flaky(tiny_policy), ServerConfig(port=0)).start_in_thread()
    c = Conn(srv.url)
    try:
        err = c.ask(good_frame(obs, "explode"))
        assert err["error"]["type"] == "inference_error" and "simulated" in err["error"]["message"]
        assert c.ask(good_frame(obs))["actions"].shape == (4, 4)
    finally:
        c.close()
        srv.stop()


def test_action_filter_applies_per_connection(tiny_policy: Any, obs: dict) -> None:
    """The safety filter hook: one filter per connection; a NaN from it is refused, never sent."""
    made: list[int] = []

    def factory() -> Any:
        made.append(1)

        def clip(actions: np.ndarray, raw: dict) -> np.ndarray:
            assert raw[STATE].shape == (10,)
            return np.clip(actions, -0.05, 0.05) if raw[STATE][0] < 5 else actions * np.nan

        return clip

    srv = PolicyServer(tiny_policy, ServerConfig(port=0), safety_factory=factory).start_in_thread()
    try:
        c = Conn(srv.url)
        assert c.meta["safety_filter"] is True
        a = c.ask(good_frame(obs))["actions"]
        assert np.abs(a).max() <= 0.05 + 1e-7
        err = c.ask(good_frame({**obs, STATE: np.full(10, 9.0, np.float32)}))
        assert err["error"]["type"] == "non_finite_actions"
        assert c.ask(good_frame(obs))["actions"].shape == (4, 4)
        c.close()
        Conn(srv.url).close()
        assert len(made) == 2
    finally:
        srv.stop()


def test_concurrent_connections_are_all_served(server: ServerThread, obs: dict, tiny_policy: Any) -> None:
    want = tiny_policy.predict_action(obs, PROMPT)
    errors: list[BaseException] = []

    def client() -> None:
        try:
            with RemotePolicy(server.url, embodiment=tiny_policy.embodiment) as r:
                for _ in range(5):
                    np.testing.assert_allclose(r.predict_action(obs, PROMPT), want, atol=1e-6)
        except BaseException as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=client) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors


def test_remote_policy_errors_and_embodiment_check(server: ServerThread, obs: dict) -> None:
    from plug_vla.core.contracts import ContractError
    from plug_vla.core.registry import EMBODIMENTS

    with RemotePolicy(server.url) as r:  # no local embodiment: built from the metadata
        assert [c.key for c in r.embodiment.cameras()] == [FRONT, WRIST]
        assert r.head.horizon == 4 and r.embodiment.raw_action_dim == 4
        with pytest.raises(RemoteError) as e:
            r.predict_action(without(obs, WRIST), PROMPT)
        assert e.value.type == "missing_key" and e.value.key == WRIST
        assert r.predict_action(obs, PROMPT).shape == (4, 4)  # same client, next request fine
    libero = EMBODIMENTS.get("libero_franka")
    with pytest.raises(ContractError, match="does not match the local embodiment"):
        RemotePolicy(server.url, embodiment=libero(libero.Config()))


def test_remote_policy_reconnects_after_a_server_restart(tiny_policy: Any, obs: dict) -> None:
    first = _server(tiny_policy)
    port = first.server.port
    r = RemotePolicy(first.url, embodiment=tiny_policy.embodiment, horizon=4, retries=5, retry_wait=0.2)
    try:
        a = r.predict_action(obs, PROMPT)
        first.stop()  # drops the connection
        second = PolicyServer(tiny_policy, ServerConfig(port=port, torch_threads=1)).start_in_thread()
        try:
            np.testing.assert_allclose(r.predict_action(obs, PROMPT), a, atol=1e-6)
        finally:
            second.stop()
        with pytest.raises(ConnectionError, match="reconnects failed|cannot connect"):
            r.predict_action(obs, PROMPT)  # nobody listens any more
    finally:
        r.close()


def test_images_of_another_size_are_resized_as_the_data_module_resizes(obs: dict, tiny_policy: Any) -> None:
    """openpi's clients send 224 px: a 224-px request to the 32-px policy gets the action of the same
    images resized by torchvision's ``resize(antialias=True)`` on uint8 (the data module's call), in
    every layout the server accepts; a float image in [0, 1] is quantized to uint8 first."""
    from torchvision.transforms.v2.functional import resize

    rng = np.random.default_rng(11)
    big = {k: rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for k in (FRONT, WRIST)}

    def small(img: np.ndarray) -> np.ndarray:  # the reference, independent of the server's code
        t = resize(torch.from_numpy(img).permute(2, 0, 1), [32, 32], antialias=True)
        return t.permute(1, 2, 0).numpy()

    want = tiny_policy.predict_action({**{k: small(v) for k, v in big.items()}, STATE: obs[STATE]}, PROMPT)
    assert np.abs(want - tiny_policy.predict_action(obs, PROMPT)).max() > 1e-4  # the images matter
    wide = rng.integers(0, 256, (96, 160, 3), dtype=np.uint8)  # another aspect ratio: resized as well
    server = PolicyServer(
        tiny_policy, ServerConfig(port=0, torch_threads=1)
    ).start_in_thread()  # 32 MiB frames
    c = Conn(server.url)
    try:
        assert c.meta["image_resize"] == "bilinear_antialias"
        for req in (
            {**big, STATE: obs[STATE]},
            {**{k: v.transpose(2, 0, 1).copy() for k, v in big.items()}, STATE: obs[STATE]},  # (C, H, W)
            {
                "observation/front": big[FRONT],
                "observation/wrist": big[WRIST],
                "observation/state": obs[STATE],
            },
        ):
            np.testing.assert_array_equal(c.ask(packb({**req, "prompt": PROMPT}))["actions"], want)
        as_float = {k: (v.astype(np.float32) / 255.0) for k, v in big.items()}  # exact levels / 255
        got = c.ask(packb({**as_float, STATE: obs[STATE], "prompt": PROMPT}))["actions"]
        np.testing.assert_array_equal(got, want)
        want_wide = tiny_policy.predict_action(
            {FRONT: small(wide), WRIST: obs[WRIST], STATE: obs[STATE]}, PROMPT
        )
        got = c.ask(packb({FRONT: wide, WRIST: obs[WRIST], STATE: obs[STATE], "prompt": PROMPT}))["actions"]
        np.testing.assert_array_equal(got, want_wide)
    finally:
        c.close()
        server.stop()


def test_command_map_reproduces_the_embodiments_to_command() -> None:
    """A client without the embodiment maps actions to commands from the metadata exactly as the
    embodiment would: libero_franka's StarVLA gripper binarized, LIBERO's own data unchanged."""
    from plug_vla.core.registry import EMBODIMENTS
    from plug_vla.serve.client import RemoteEmbodiment
    from plug_vla.serve.server import command_map

    cls = EMBODIMENTS.get("libero_franka")
    acts = np.random.default_rng(0).uniform(-1.2, 1.2, (5, 7)).astype(np.float32)
    acts[:, 6] = [0.0, 0.2, 0.5, 0.51, 1.0]
    for conv in ("open_1_close_0", "open_neg1_close_pos1"):
        emb = cls(cls.Config(gripper_convention=conv))
        remote = RemoteEmbodiment({"command": command_map(emb)})
        assert remote.command == "grippers"
        np.testing.assert_array_equal(remote.to_command(acts), emb.to_command(acts))
    starvla = RemoteEmbodiment({"command": command_map(cls(cls.Config(gripper_convention="open_1_close_0")))})
    np.testing.assert_array_equal(starvla.to_command(acts)[:, 6], [1, 1, 1, -1, -1])  # 1 - 2 (g > 0.5)
    np.testing.assert_array_equal(starvla.to_command(acts)[:, :6], acts[:, :6])
    demo = EMBODIMENTS.get("demo_arm")
    assert command_map(demo(demo.Config())) == {"kind": "identity"}

    class Odd(cls):  # a to_command the metadata cannot express: the client must refuse it
        def to_command(self, actions: np.ndarray) -> np.ndarray:
            return np.asarray(actions) * 2.0

    odd = RemoteEmbodiment({"command": command_map(Odd(cls.Config()))})
    from plug_vla.core.contracts import ContractError

    with pytest.raises(ContractError, match="own to_command"):
        odd.to_command(acts)

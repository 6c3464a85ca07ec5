"""A hardened, openpi-compatible websocket policy server for one policy directory.

Wire protocol (openpi's ``WebsocketPolicyServer`` / ``WebsocketClientPolicy``, msgpack-numpy frames):

- On connect the server sends one binary frame: msgpack of the metadata dict (:meth:`PolicyServer.metadata`:
  horizon / chunk size, action dim, camera and state keys, image shapes, embodiment, normalization keys,
  the accepted key aliases).
- Each request is one binary frame: msgpack of the observation dict (the embodiment's dataset keys, or an
  alias such as openpi LIBERO's ``observation/image``; nested maps are flattened to ``a/b`` keys first) plus
  the instruction under ``prompt``. The reply is msgpack of
  ``{"actions": float32 (H, D), "server_timing": {"infer_ms", "decode_ms", "prev_total_ms"}}``.
- ``GET /healthz`` answers 200 ``OK`` on the same port (no API key needed: it is a liveness probe).
- With an API key configured, the websocket handshake needs ``Authorization: Api-Key <key>`` (else 401).

Unlike openpi's server (which sends a traceback and closes the connection on any exception), every bad
request gets one error reply and the connection keeps serving. The error reply is, per connection:

- ``text`` (default): a text frame ``"plug_vla server error [<type>] <key>: <message>"``. openpi's client
  treats any text reply as an error and raises ``RuntimeError`` with it, so unmodified openpi clients see
  a readable error instead of a ``KeyError: 'actions'`` on a dict they did not expect.
- ``msgpack``: a binary frame ``{"error": {"type", "message", "key"}, "ok": False, "status": "error"}``
  (StarVLA's clients check ``status`` / ``ok``). A client asks for it with the header
  ``X-Plug-VLA-Errors: msgpack`` or the query ``?errors=msgpack``; :class:`~plug_vla.serve.client.RemotePolicy`
  does. The metadata frame states the format chosen (``error_format``).

StarVLA's message format (:mod:`plug_vla.serve.starvla`: ``{"examples": [...]}`` requests, optionally in
its ``type`` / ``request_id`` / ``payload`` wrapper; ``{"status", "ok", "data": {"actions": (B, H, D)}}``
replies) is answered on the same port (``wire="auto"``: per request, by its keys), and the metadata frame
carries StarVLA's handshake keys (``action_chunk_size`` ...) beside ours. ``wire="starvla"`` sends
StarVLA's metadata names exactly and answers every frame, undecodable ones too, in its form;
``wire="openpi"`` refuses StarVLA messages. Once a connection has sent a StarVLA request, its errors
come in StarVLA's form.

Frames above ``Limits.max_frame_bytes`` get a ``frame_too_large`` reply; frames above
``ServerConfig.hard_max_frame_bytes`` are cut off by websockets itself (close code 1009), which ends that
connection only. Inference runs in one worker thread per server, so the event loop keeps answering pings,
health checks and other connections while the model runs. Requests from different connections that wait at
the same time are run as one batched forward pass (``ServerConfig.max_batch``, ``batch_wait_ms``; see
:meth:`PolicyServer._batch_loop`): each keeps its own chunking / safety filter, wire format and error reply,
and its chunk is the one it would have got alone (``VLAPolicy.predict_actions``). Where a safety
filter is configured (``plug-vla serve --safety``, see :mod:`plug_vla.serve.safety_hook`), each connection
gets its own and every chunk passes through it before the reply; a reply never carries NaN or Inf.
"""

from __future__ import annotations

import asyncio
import hmac
import http
import itertools
import logging
import math
import threading
import time
import urllib.parse
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import websockets
from websockets.asyncio.server import Request, Response, Server, ServerConnection, serve

from plug_vla.serve import starvla
from plug_vla.serve.protocol import DEFAULT_LIMITS, Limits, ProtocolError, packb, unpackb

log = logging.getLogger(__name__)

ErrorFormat = Literal["auto", "text", "msgpack"]
WireFormat = Literal["auto", "openpi", "starvla"]
ERROR_HEADER = "X-Plug-VLA-Errors"
PROTOCOL_VERSION = 1

# openpi-style keys per embodiment (registry name), as references to the embodiment's own declaration:
# "camera:<slot>" is that camera slot's dataset key, "state" the (single) state key. References follow a
# config that renames dataset keys (e.g. libero_franka's wrist_key), unlike literal key names would.
EMBODIMENT_ALIASES: dict[str, dict[str, str]] = {
    # openpi's LIBERO example client (examples/libero/main.py)
    "libero_franka": {
        "observation/image": "camera:image",
        "observation/wrist_image": "camera:wrist_image",
        "observation/state": "state",
    },
    # openpi's ALOHA clients: {"images": {"cam_high": ..., ...}, "state": ...}
    "aloha": {
        "images/cam_high": "camera:cam_high",
        "images/cam_low": "camera:cam_low",
        "images/cam_left_wrist": "camera:cam_left_wrist",
        "images/cam_right_wrist": "camera:cam_right_wrist",
        "state": "state",
    },
}
PROMPT_KEYS: tuple[str, ...] = ("prompt", "instruction", "task")


class ActionFilter(Protocol):
    """What the server applies to every predicted chunk, in the worker thread, before the output check.

    ``plug_vla.serve.safety_hook.ChunkSafety`` adapts ``plug_vla.serve.safety.SafetyFilter`` to it. A filter
    may raise ProtocolError to refuse the chunk, and may expose ``last_report`` (a plain dict), which
    the reply carries under ``safety``.
    """

    def __call__(self, actions: np.ndarray, raw_obs: Mapping[str, np.ndarray]) -> np.ndarray: ...


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"  # loopback unless told otherwise: a policy server moves a robot
    port: int = 8000  # 0 picks a free port
    api_key: str | None = None
    aliases: dict[str, str] = field(default_factory=dict)  # wire key -> dataset key (wins over defaults)
    default_aliases: bool = True  # openpi-style keys (EMBODIMENT_ALIASES, observation/<slot>, images/<slot>)
    prompt_keys: tuple[str, ...] = PROMPT_KEYS  # the first one present is the instruction
    default_prompt: str | None = None  # used when no prompt key is sent (else: missing_key error)
    max_prompt_chars: int = 4096
    error_format: ErrorFormat = "auto"  # auto: msgpack if the client asks for it, else text
    limits: Limits = DEFAULT_LIMITS
    hard_max_frame_bytes: int | None = None  # websockets' max_size; default 2x limits.max_frame_bytes
    torch_threads: int | None = None  # torch intra-op threads of the inference worker
    log_requests: bool = True
    wire: WireFormat = "auto"  # which message formats are answered (module docstring)
    unnorm_key: str | None = None  # StarVLA's statistics name for this policy (default: the embodiment's)
    ckpt_path: str | None = None  # the policy directory, for StarVLA's metadata
    max_batch: int = 8  # requests of different connections run as one forward pass; 1: one at a time
    # how long the first waiting request waits for other open connections' requests (0: batch only
    # what is already queued); never waited when every open connection already has one queued
    batch_wait_ms: float = 2.0


@dataclass
class _Job:
    """One prepared request waiting for a forward pass, with its connection's own filter."""

    raw: dict[str, np.ndarray]
    prompt: str
    action_filter: ActionFilter | None
    conn: int
    future: asyncio.Future[tuple[np.ndarray, float, int]]


def _stack_key(raw: Mapping[str, Any]) -> tuple[tuple[str, tuple[int, ...], str], ...]:
    """Requests with the same keys, shapes and dtypes stack into one batch (an absent optional camera,
    CHW vs HWC images or float64 state each make their own group)."""
    return tuple(sorted((k, tuple(np.shape(v)), np.asarray(v).dtype.str) for k, v in raw.items()))


def resolve_aliases(
    embodiment: Any, registry_name: str | None, extra: Mapping[str, str] | None = None, defaults: bool = True
) -> dict[str, str]:
    """wire key -> dataset key for one embodiment: per-embodiment table, generic openpi-style, then ``extra``."""
    cams = {c.name: c.key for c in embodiment.cameras()}
    state = sorted({k.key for k in embodiment.state_keys()})
    known = set(cams.values()) | set(state)
    out: dict[str, str] = {}
    if defaults:
        for n, key in cams.items():
            out[f"observation/{n}"] = key
            out[f"images/{n}"] = key
        if len(state) == 1:
            out["observation/state"] = state[0]
            out["state"] = state[0]
        for wire, ref in EMBODIMENT_ALIASES.get(registry_name or "", {}).items():
            if ref.startswith("camera:") and ref[7:] in cams:
                out[wire] = cams[ref[7:]]
            elif ref == "state" and len(state) == 1:
                out[wire] = state[0]
    for wire, key in (extra or {}).items():
        if key not in known:
            from plug_vla.core.config import ConfigError

            raise ConfigError(
                f"serve alias {wire!r} -> {key!r}: not a camera or state key of the embodiment "
                f"({', '.join(sorted(known))})"
            )
        out[wire] = key
    return {w: k for w, k in out.items() if w != k and w not in known}


def flatten(obs: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested maps (openpi ALOHA's ``images: {cam_high: ...}``) -> ``images/cam_high`` keys."""
    out: dict[str, Any] = {}
    for k, v in obs.items():
        name = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict):
            out.update(flatten(v, name))
        else:
            out[name] = v
    return out


class ObservationSpec:
    """Checks one decoded request against the embodiment and returns ``(raw_obs, prompt)`` for the policy.

    Every refusal is a ProtocolError naming the key (as the client sent it) and what was expected, so the
    policy never sees an observation it would have to fail on halfway through inference.
    """

    def __init__(self, embodiment: Any, aliases: Mapping[str, str], config: ServerConfig) -> None:
        self.embodiment = embodiment
        self.aliases = dict(aliases)
        self.config = config
        self.cameras = list(embodiment.cameras())
        allow_missing = bool(getattr(embodiment.config, "allow_missing_cameras", False))
        self.optional = {c.key for c in self.cameras if c.optional or allow_missing}
        need: dict[str, int] = {}
        for vk in embodiment.state_keys():
            need[vk.key] = max(need.get(vk.key, 0), vk.start + vk.dim)
        self.state_dims = need
        self.wire_names: dict[str, list[str]] = {}
        for wire, key in self.aliases.items():
            self.wire_names.setdefault(key, []).append(wire)

    def _name(self, key: str) -> str:
        alts = self.wire_names.get(key)
        return f"{key!r} (or {', '.join(repr(a) for a in sorted(alts))})" if alts else repr(key)

    def prepare(self, obs: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], str]:
        flat = flatten(obs)
        prompt = self._prompt(flat)
        mapped: dict[str, tuple[str, Any]] = {}
        for wire, v in flat.items():
            if wire in self.config.prompt_keys:
                continue
            key = self.aliases.get(wire, wire)
            if key in mapped:
                raise ProtocolError("duplicate_key", f"sent as both {mapped[key][0]!r} and {wire!r}", key)
            mapped[key] = (wire, v)
        raw: dict[str, np.ndarray] = {}
        for c in self.cameras:
            if c.key not in mapped:
                if c.key in self.optional:
                    continue
                raise ProtocolError(
                    "missing_key", f"camera {c.name!r} is missing: send {self._name(c.key)}", c.key
                )
            wire, v = mapped[c.key]
            raw[c.key] = self._image(wire, v, tuple(c.shape))
        for key, dim in self.state_dims.items():
            if key not in mapped:
                raise ProtocolError(
                    "missing_key", f"state is missing: send {self._name(key)} ({dim} values)", key
                )
            wire, v = mapped[key]
            raw[key] = self._vector(wire, v, dim)
        return raw, prompt

    def _prompt(self, flat: Mapping[str, Any]) -> str:
        for k in self.config.prompt_keys:
            if k in flat:
                p = flat[k]
                if isinstance(p, bytes):
                    try:
                        p = p.decode("utf-8")
                    except UnicodeDecodeError:
                        raise ProtocolError("bad_prompt", "prompt bytes are not UTF-8", k) from None
                if isinstance(p, np.ndarray) and p.ndim == 0:
                    p = p.item()
                if not isinstance(p, str):
                    raise ProtocolError("bad_prompt", f"prompt must be a string, got {type(p).__name__}", k)
                if len(p) > self.config.max_prompt_chars:
                    raise ProtocolError(
                        "bad_prompt", f"prompt of {len(p)} chars, at most {self.config.max_prompt_chars}", k
                    )
                return p
        if self.config.default_prompt is not None:
            return self.config.default_prompt
        raise ProtocolError(
            "missing_key",
            f"no instruction: send it as {self.config.prompt_keys[0]!r}",
            self.config.prompt_keys[0],
        )

    @staticmethod
    def _image(wire: str, v: Any, chw: tuple[int, ...]) -> np.ndarray:
        if not isinstance(v, np.ndarray):
            raise ProtocolError("bad_type", f"image must be a numpy array, got {type(v).__name__}", wire)
        if not (v.dtype == np.uint8 or v.dtype.kind == "f"):
            raise ProtocolError(
                "bad_dtype", f"image dtype {v.dtype} refused: send uint8 (or float in [0, 1])", wire
            )
        hwc = (chw[1], chw[2], chw[0])
        resize_to: bool | None = None  # None: the policy's size already; else channels-last or not
        if v.shape not in (hwc, chw):
            c = chw[0]
            if v.ndim == 3 and v.shape[-1] == c and min(v.shape[:2]) > 0:
                resize_to = True
            elif v.ndim == 3 and v.shape[0] == c and min(v.shape[1:]) > 0:
                resize_to = False
            else:
                raise ProtocolError(
                    "bad_shape",
                    f"image shape {tuple(v.shape)}: expected {c} channels, as (H, W, {c}) or ({c}, H, W) "
                    f"(any H, W is resized to the policy's {chw[1]} x {chw[2]})",
                    wire,
                )
        if v.dtype.kind == "f":
            if not np.isfinite(v).all():
                raise ProtocolError("bad_value", "image holds NaN or Inf", wire)
            if v.size and (v.min() < 0.0 or v.max() > 1.0):
                raise ProtocolError(
                    "bad_value", "float images must be in [0, 1] (send uint8 for 0..255)", wire
                )
        if resize_to is not None:  # openpi's clients send 224 px whatever the policy reads
            return resize_image(v, (chw[1], chw[2]), channels_last=resize_to)
        return v

    @staticmethod
    def _vector(wire: str, v: Any, dim: int) -> np.ndarray:
        if isinstance(v, list) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            v = np.asarray(v, dtype=np.float64)
        if not isinstance(v, np.ndarray):
            raise ProtocolError("bad_type", f"state must be a numpy array, got {type(v).__name__}", wire)
        if v.dtype.kind not in "iuf":
            raise ProtocolError("bad_dtype", f"state dtype {v.dtype} refused: send a float array", wire)
        if v.ndim != 1 or v.shape[0] < dim:
            raise ProtocolError("bad_shape", f"state shape {tuple(v.shape)}, expected ({dim},)", wire)
        if not np.isfinite(v).all():
            raise ProtocolError("bad_value", "state holds NaN or Inf", wire)
        return v


def describe(policy: Any, aliases: Mapping[str, str], config: ServerConfig, safety: bool) -> dict[str, Any]:
    """The metadata frame: what a client needs to build requests and check it talks to the right policy."""
    emb = policy.embodiment
    sel = getattr(emb, "selected", None)
    cams = list(emb.cameras())
    meta: dict[str, Any] = {
        "server": "plug_vla",
        "protocol_version": PROTOCOL_VERSION,
        "embodiment": sel.name if sel is not None else emb.name,
        "embodiment_class": emb.name,
        "backbone": getattr(
            getattr(policy.backbone, "selected", None), "name", type(policy.backbone).__name__
        ),
        "head": getattr(getattr(policy.head, "selected", None), "name", type(policy.head).__name__),
        "horizon": int(policy.head.horizon),
        "chunk_size": int(policy.head.horizon),
        "action_dim": int(emb.raw_action_dim),
        "state_dim": int(emb.raw_state_dim),
        "camera_keys": [c.key for c in cams],
        "camera_names": [c.name for c in cams],
        "optional_cameras": [
            c.key for c in cams if c.optional or getattr(emb.config, "allow_missing_cameras", False)
        ],
        "image_shapes": {c.key: list(c.shape) for c in cams},  # (C, H, W); (H, W, C) is accepted too
        "state_keys": sorted({k.key for k in emb.state_keys()}),
        "state_dims": {k.key: int(k.start + k.dim) for k in emb.state_keys()},
        "action_keys": [{"key": k.key, "start": int(k.start), "dim": int(k.dim)} for k in emb.action_keys()],
        "normalization_keys": sorted((emb.stats or {}).keys()),
        "normalization_modes": {
            f"{g}:{k.slice_name}": k.norm
            for g, keys in (("state", emb.state_keys()), ("action", emb.action_keys()))
            for k in keys
        },
        "fps": emb.fps,
        "prompt_key": config.prompt_keys[0] if config.prompt_keys else None,
        "aliases": dict(aliases),
        "max_frame_bytes": config.limits.max_frame_bytes,
        "safety_filter": safety,
        # images of another (H, W) are resized to image_shapes (ObservationSpec._image: resize_image)
        "image_resize": "bilinear_antialias",
        # what a client without the policy directory needs (plug-vla eval --server URL)
        "command": command_map(emb),
        "recipe": _recipe_sections(policy),
        "checkpoint": _checkpoint(config.ckpt_path),
    }
    return meta


def _recipe_sections(policy: Any) -> dict[str, Any]:
    """The recipe's ``sim`` and ``eval`` sections (the simulator, its protocol, episodes, chunking)."""
    recipe = getattr(getattr(policy, "meta", None), "recipe", None) or {}
    return {k: recipe[k] for k in ("sim", "eval") if isinstance(recipe.get(k), Mapping)}


def _checkpoint(path: str | None) -> str:
    from plug_vla.evaluation.evaluate import checkpoint_label

    return checkpoint_label(path) if path else "server"


def command_map(emb: Any) -> dict[str, Any]:
    """``Embodiment.to_command`` as data, for a client without the embodiment: ``identity``; ``grippers``
    (raw action indices and their data's convention, mapped to -1 open / +1 close as libero_franka
    does); or ``custom`` when the embodiment's own mapping is neither (checked on probe actions)."""
    from plug_vla.embodiments.base import Embodiment
    from plug_vla.embodiments.gripper import to_open_neg1_close_pos1

    if getattr(type(emb), "to_command", Embodiment.to_command) is Embodiment.to_command:
        return {"kind": "identity"}
    offsets, i = {}, 0
    for vk in emb.action_keys():
        for j in range(vk.dim):
            offsets[(vk.key, vk.start + j)] = i + j
        i += vk.dim
    grippers = [
        {"index": offsets[(g.key, g.index)], "convention": str(g.convention)}
        for g in emb.grippers()
        if (g.key, g.index) in offsets
    ]
    probe = np.tile(np.linspace(-1.5, 1.5, 13, dtype=np.float32)[:, None], (1, i))
    want = np.asarray(emb.to_command(probe.copy()), dtype=np.float32)
    got = probe.copy()
    for g in grippers:
        got[:, g["index"]] = to_open_neg1_close_pos1(got[:, g["index"]], g["convention"])
    if want.shape == got.shape and np.array_equal(want, got):
        return {"kind": "grippers" if grippers else "identity", "grippers": grippers}
    return {"kind": "custom"}


def resize_image(img: np.ndarray, size: tuple[int, int], channels_last: bool) -> np.ndarray:
    """An image of any (H, W) -> ``size`` as (H, W, C) uint8: bilinear with antialiasing on uint8, the
    call the data module resizes its images with (``torchvision.transforms.v2.functional.resize``,
    ``antialias=True``); float images in [0, 1] become uint8 first, as ``Embodiment.encode`` does."""
    import torch
    from torchvision.transforms.v2.functional import resize

    t = torch.from_numpy(np.ascontiguousarray(img))
    if channels_last:
        t = t.permute(2, 0, 1)
    if t.dtype != torch.uint8:
        t = (t.float() * 255.0).round_().clamp_(0, 255).to(torch.uint8)
    return resize(t, list(size), antialias=True).permute(1, 2, 0).contiguous().numpy()


class PolicyServer:
    """Serves one policy (anything with VLAPolicy's ``predict_action`` / ``embodiment`` / ``head.horizon``).

    ``safety_factory`` builds one action filter per connection (so a stateful filter, e.g. a rate
    limit against the previous command, tracks one client); None serves the policy's actions as they are.
    """

    def __init__(
        self,
        policy: Any,
        config: ServerConfig | None = None,
        safety_factory: Callable[[], ActionFilter] | None = None,
    ) -> None:
        self.policy = policy
        self.config = config or ServerConfig()
        self.safety_factory = safety_factory
        emb = policy.embodiment
        sel = getattr(emb, "selected", None)
        self.aliases = resolve_aliases(
            emb, sel.name if sel is not None else None, self.config.aliases, self.config.default_aliases
        )
        self.spec = ObservationSpec(emb, self.aliases, self.config)
        self.metadata = describe(policy, self.aliases, self.config, safety_factory is not None)
        self.unnorm_key = starvla.unnorm_key_of(policy, self.config.unnorm_key)
        if self.config.wire != "openpi":
            full = self.config.wire == "starvla"
            sv = starvla.metadata(policy, self.config.ckpt_path, self.unnorm_key, full=full)
            self.metadata = {**sv, **{k: v for k, v in self.metadata.items() if full is False or k not in sv}}
        self._executor = ThreadPoolExecutor(
            1, thread_name_prefix="plug-vla-infer", initializer=self._init_worker
        )
        if int(self.config.max_batch) < 1 or float(self.config.batch_wait_ms) < 0:
            raise ValueError(
                f"max_batch {self.config.max_batch} (>= 1) / batch_wait_ms {self.config.batch_wait_ms} (>= 0)"
            )
        self._pending: deque[_Job] = deque()
        self._wake: asyncio.Event | None = None
        self._batch_task: asyncio.Task[None] | None = None
        self._open_conns = 0
        self._server: Server | None = None
        self._conn_ids = itertools.count(1)
        self.host: str = self.config.host
        self.port: int = self.config.port

    def _init_worker(self) -> None:
        if self.config.torch_threads:
            import torch

            torch.set_num_threads(int(self.config.torch_threads))

    # -- lifecycle -------------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind and start accepting; ``self.port`` is the real port afterwards (also with port 0)."""
        limit = self.config.hard_max_frame_bytes or 2 * self.config.limits.max_frame_bytes
        self._server = await serve(
            self._handler, self.config.host, self.config.port, compression=None, max_size=limit,
            process_request=self._process_request, server_header="plug_vla",
        )  # fmt: skip
        sock = next(iter(self._server.sockets))
        self.host, self.port = sock.getsockname()[:2]

    async def serve_forever(self, ready: Callable[[str, int], None] | None = None) -> None:
        if self._server is None:
            await self.start()
        if ready is not None:
            ready(self.host, self.port)
        assert self._server is not None
        try:
            await self._server.serve_forever()
        except asyncio.CancelledError:
            pass
        finally:
            await self.close()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        if self._batch_task is not None:
            self._batch_task.cancel()
            self._batch_task = None
        while self._pending:
            self._pending.popleft().future.cancel()
        self._executor.shutdown(wait=False)

    def start_in_thread(self) -> ServerThread:
        """Run the server on its own event loop in a daemon thread (tests, notebooks, embedding)."""
        return ServerThread(self).start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # -- HTTP ------------------------------------------------------------------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        path = urllib.parse.urlsplit(request.path).path
        if path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        key = self.config.api_key
        if key:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {key}".encode()):
                log.warning("refused %s: missing or wrong API key", connection.remote_address)
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED,
                    "missing or wrong API key (send 'Authorization: Api-Key <key>')\n",
                )
        return None

    def _error_format(self, ws: ServerConnection) -> Literal["text", "msgpack"]:
        if self.config.error_format != "auto":
            return self.config.error_format
        req = ws.request
        asked = req.headers.get(ERROR_HEADER, "") if req is not None else ""
        if not asked and req is not None:
            asked = urllib.parse.parse_qs(urllib.parse.urlsplit(req.path).query).get("errors", [""])[0]
        return "msgpack" if asked.strip().lower() == "msgpack" else "text"

    # -- websocket ---------------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        cid = next(self._conn_ids)
        fmt = self._error_format(ws)
        action_filter = self.safety_factory() if self.safety_factory is not None else None
        log.info("conn %d from %s opened (errors as %s)", cid, ws.remote_address, fmt)
        await ws.send(packb({**self.metadata, "error_format": fmt}))
        prev_total: float | None = None
        n = 0
        # errors in StarVLA's form once it spoke it; the id groups its queued requests (_others_may_send)
        conn: dict[str, Any] = {"starvla": self.config.wire == "starvla", "id": cid}
        self._open_conns += 1
        try:
            async for message in ws:
                n += 1
                t0 = time.perf_counter()
                try:
                    reply, timing = await self._answer(message, action_filter, conn)
                    if prev_total is not None and "server_timing" in reply:
                        reply["server_timing"]["prev_total_ms"] = prev_total
                    await ws.send(packb(reply))
                    prev_total = (time.perf_counter() - t0) * 1000
                    if self.config.log_requests:
                        log.info(
                            "conn %d req %d ok: decode %.2f ms, infer %.1f ms, total %.1f ms, %d bytes in, "
                            "batch %d",
                            cid,
                            n,
                            timing["decode_ms"],
                            timing["infer_ms"],
                            prev_total,
                            len(message),
                            int(timing.get("batch", 0)),
                        )
                except ProtocolError as e:
                    log.warning("conn %d req %d refused [%s] %s", cid, n, e.type, e)
                    if conn["starvla"]:
                        await ws.send(packb(starvla.error_reply("default", str(e), e.type, e.key)))
                    else:
                        await self._send_error(ws, fmt, e.type, e.message, e.key)
                except websockets.ConnectionClosed:
                    raise
                except Exception as e:  # a policy failure: report it, keep serving
                    log.exception("conn %d req %d: inference failed", cid, n)
                    msg = f"{type(e).__name__}: {e}"[:2000]
                    if conn["starvla"]:
                        await ws.send(packb(starvla.error_reply("default", msg, "inference_error")))
                    else:
                        await self._send_error(ws, fmt, "inference_error", msg, None)
        except websockets.ConnectionClosed as e:
            log.info("conn %d closed abnormally (%s)", cid, e)
        finally:
            self._open_conns -= 1
            if self._wake is not None:  # a batch waiting for this connection need not wait any more
                self._wake.set()
        log.info("conn %d closed after %d requests", cid, n)

    async def _send_error(
        self, ws: ServerConnection, fmt: str, kind: str, message: str, key: str | None
    ) -> None:
        if fmt == "msgpack":
            await ws.send(
                packb(
                    {"error": {"type": kind, "message": message, "key": key}, "ok": False, "status": "error"}
                )
            )
        else:
            where = f" {key}:" if key else ""
            await ws.send(f"plug_vla server error [{kind}]{where} {message}")

    async def _answer(
        self, message: str | bytes, action_filter: ActionFilter | None, conn: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, float]]:
        """One frame -> its reply and timing (``timing["batch"]``: the size of the forward pass it was in,
        for the log only: the reply's ``server_timing`` keeps openpi's keys)."""
        t0 = time.perf_counter()
        obs = unpackb(message, self.config.limits)
        if self.config.wire == "starvla" or (self.config.wire == "auto" and starvla.is_starvla(obs)):
            if conn is not None:
                conn["starvla"] = True
            return await self._answer_starvla(obs, action_filter, t0, conn)
        raw, prompt = self.spec.prepare(obs)
        decode_ms = (time.perf_counter() - t0) * 1000
        cid = int((conn or {}).get("id", 0))
        actions, infer_ms, batch = await self._submit(raw, prompt, action_filter, cid)
        timing = {"infer_ms": infer_ms, "decode_ms": decode_ms}
        reply: dict[str, Any] = {"actions": actions, "server_timing": dict(timing)}
        report = getattr(action_filter, "last_report", None)
        if report is not None:
            reply["safety"] = report
        return reply, {**timing, "batch": float(batch)}

    async def _answer_starvla(
        self,
        msg: dict[str, Any],
        action_filter: ActionFilter | None,
        t0: float,
        conn: dict[str, Any] | None = None,
    ) -> tuple[dict[str, Any], dict[str, float]]:
        """One StarVLA message -> its reply; a bad request is answered in StarVLA's error form."""
        rid = "default"
        try:
            mtype, rid, payload = starvla.route(msg)
            if mtype == "ping":
                return starvla.ping_reply(rid), {
                    "infer_ms": 0.0,
                    "decode_ms": (time.perf_counter() - t0) * 1e3,
                }
            if mtype not in starvla.INFER_TYPES:
                reply = starvla.error_reply(
                    rid, f"Unsupported message type {mtype!r}", "bad_type", "type", "unknown"
                )
                return reply, {"infer_ms": 0.0, "decode_ms": 0.0}
            examples = starvla.check_payload(payload, [self.unnorm_key])
            items = [starvla.prepare_example(self.spec, ex, i) for i, ex in enumerate(examples)]
            decode_ms = (time.perf_counter() - t0) * 1000
            cid = int((conn or {}).get("id", 0))
            # the examples queue in order (the connection's filter sees them in order) and batch together
            done = await asyncio.gather(
                *(self._submit(raw, prompt, action_filter, cid) for raw, prompt in items),
                return_exceptions=True,
            )
            for d in done:
                if isinstance(d, BaseException):
                    raise d
            chunks = [d[0] for d in done]  # type: ignore[index]
            infer_ms = max((d[1] for d in done), default=0.0)  # type: ignore[index]
            batch = max((d[2] for d in done), default=0)  # type: ignore[index]
        except ProtocolError as e:
            return starvla.error_reply(rid, str(e), e.type, e.key), {"infer_ms": 0.0, "decode_ms": 0.0}
        except Exception as e:  # a policy failure: StarVLA's error form with the request's id, keep serving
            log.exception("StarVLA request %s: inference failed", rid)
            msg = f"{type(e).__name__}: {e}"[:2000]
            return starvla.error_reply(rid, msg, "inference_error"), {"infer_ms": 0.0, "decode_ms": 0.0}
        timing = {"infer_ms": infer_ms, "decode_ms": decode_ms}
        reply = starvla.ok_reply(rid, np.stack(chunks))
        reply["server_timing"] = dict(timing)
        return reply, {**timing, "batch": float(batch)}

    # -- batching ----------------------------------------------------------------------------------
    async def _submit(
        self, raw: dict[str, np.ndarray], prompt: str, action_filter: ActionFilter | None, conn: int
    ) -> tuple[np.ndarray, float, int]:
        """Queue one prepared request for the batcher; its (actions, infer_ms, batch size)."""
        loop = asyncio.get_running_loop()
        if self._batch_task is None or self._batch_task.done():
            self._wake = asyncio.Event()
            self._batch_task = loop.create_task(self._batch_loop(), name="plug-vla-batcher")
        assert self._wake is not None
        job = _Job(raw, prompt, action_filter, conn, loop.create_future())
        self._pending.append(job)
        self._wake.set()
        return await job.future

    def _others_may_send(self) -> bool:
        """Whether some open connection has no request queued yet, so waiting could grow the batch."""
        return len({j.conn for j in self._pending}) < self._open_conns

    async def _batch_loop(self) -> None:
        """Take what is queued (up to ``max_batch``), run it in the worker thread, repeat.

        While a forward runs, new requests queue; the next batch takes them all at once. The first one
        of a batch waits at most ``batch_wait_ms`` for more, and only while an open connection has
        none queued, so a lone client never waits."""
        assert self._wake is not None
        loop = asyncio.get_running_loop()
        cap = int(self.config.max_batch)
        wait = float(self.config.batch_wait_ms) / 1000
        while True:
            while not self._pending:
                self._wake.clear()
                await self._wake.wait()
            if cap > 1 and wait > 0:
                deadline = loop.time() + wait
                while len(self._pending) < cap and self._others_may_send():
                    left = deadline - loop.time()
                    if left <= 0:
                        break
                    self._wake.clear()
                    try:
                        async with asyncio.timeout(left):
                            await self._wake.wait()
                    except TimeoutError:
                        break
            jobs = [self._pending.popleft() for _ in range(min(cap, len(self._pending)))]
            jobs = [j for j in jobs if not j.future.done()]  # a closed connection's
            if not jobs:
                continue
            try:
                results = await loop.run_in_executor(self._executor, self._infer_batch, jobs)
            except asyncio.CancelledError:
                for j in jobs:
                    j.future.cancel()
                raise
            except Exception as e:  # the executor is shut down (closing)
                results = [e] * len(jobs)
            for j, res in zip(jobs, results, strict=True):
                if j.future.done():
                    continue
                if isinstance(res, BaseException):
                    j.future.set_exception(res)
                else:
                    j.future.set_result(res)

    def _infer_batch(self, jobs: list[_Job]) -> list[tuple[np.ndarray, float, int] | BaseException]:
        """Worker thread: one forward pass per group of stackable requests (``predict_actions``), then
        each request's own filter and output checks in queue order. A request whose connection runs
        the policy itself (RTC's ``plan``), or a policy without ``predict_actions``, runs alone. If a
        batched forward fails, its requests run again one at a time, so each gets its own answer."""
        chunks: list[np.ndarray | BaseException | None] = [None] * len(jobs)
        ms = [0.0] * len(jobs)
        sizes = [1] * len(jobs)
        batched = getattr(self.policy, "predict_actions", None) if len(jobs) > 1 else None
        groups: dict[Any, list[int]] = {}
        for i, j in enumerate(jobs):
            alone = batched is None or getattr(j.action_filter, "plan", None) is not None
            groups.setdefault(("alone", i) if alone else _stack_key(j.raw), []).append(i)
        for idx in groups.values():
            if len(idx) > 1 and batched is not None:
                t0 = time.perf_counter()
                try:
                    out = list(batched([jobs[i].raw for i in idx], [jobs[i].prompt for i in idx]))
                    if len(out) != len(idx):
                        raise ValueError(
                            f"predict_actions returned {len(out)} chunks for {len(idx)} requests"
                        )
                except Exception as e:
                    log.warning(
                        "batched forward of %d requests failed (%s: %s); running them one at a time",
                        len(idx), type(e).__name__, str(e)[:200],
                    )  # fmt: skip
                else:
                    batch_ms = (time.perf_counter() - t0) * 1000
                    for i, a in zip(idx, out, strict=True):
                        chunks[i], ms[i], sizes[i] = np.asarray(a), batch_ms, len(idx)
                    continue
            for i in idx:
                t0 = time.perf_counter()
                try:
                    chunks[i] = self._predict_one(jobs[i].raw, jobs[i].prompt, jobs[i].action_filter)
                except Exception as e:
                    chunks[i] = e
                ms[i] = (time.perf_counter() - t0) * 1000
        results: list[tuple[np.ndarray, float, int] | BaseException] = []
        for i, j in enumerate(jobs):
            c = chunks[i]
            if isinstance(c, BaseException):
                results.append(c)
                continue
            assert c is not None
            t0 = time.perf_counter()
            try:
                actions = self._finish(c, j.raw, j.action_filter)
            except Exception as e:
                results.append(e)
                continue
            results.append((actions, ms[i] + (time.perf_counter() - t0) * 1000, sizes[i]))
        return results

    def _infer(
        self, raw: dict[str, np.ndarray], prompt: str, action_filter: ActionFilter | None
    ) -> tuple[np.ndarray, float]:
        """Runs in the worker thread: the model, then the safety filter, then an output check."""
        t0 = time.perf_counter()
        actions = self._finish(self._predict_one(raw, prompt, action_filter), raw, action_filter)
        return actions, (time.perf_counter() - t0) * 1000

    def _predict_one(
        self, raw: dict[str, np.ndarray], prompt: str, action_filter: ActionFilter | None
    ) -> np.ndarray:
        """One request alone: the policy's ``predict_action``, or the connection's RTC ``plan``."""
        from plug_vla.core.contracts import ContractError

        plan = getattr(action_filter, "plan", None)  # RTC: the connection's executor runs the policy
        try:
            if plan is not None:
                return np.asarray(plan(raw, prompt))
            return np.asarray(self.policy.predict_action(raw, prompt))
        except ContractError as e:
            raise ProtocolError("bad_observation", str(e)) from None

    def _finish(
        self, actions: np.ndarray, raw: dict[str, np.ndarray], action_filter: ActionFilter | None
    ) -> np.ndarray:
        """The connection's filter (unless its ``plan`` already applied it), then the output checks."""
        if action_filter is not None and getattr(action_filter, "plan", None) is None:
            actions = np.asarray(action_filter(actions, raw))
        if actions.ndim != 2 or not math.prod(actions.shape):
            raise ProtocolError(
                "bad_output", f"policy returned actions of shape {actions.shape}, expected (H, D)"
            )
        if not np.isfinite(actions).all():  # never send NaN to a robot
            raise ProtocolError(
                "non_finite_actions", "the policy produced NaN or Inf actions; nothing was sent"
            )
        return np.ascontiguousarray(actions, dtype=np.float32)


class ServerThread:
    """A PolicyServer on a private event loop in a daemon thread; ``stop()`` closes it."""

    def __init__(self, server: PolicyServer) -> None:
        self.server = server
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name="plug-vla-serve", daemon=True)
        self._started = threading.Event()
        self._error: BaseException | None = None

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self.server.start())
        except BaseException as e:  # bind failures surface in start()
            self._error = e
            self._started.set()
            return
        self._started.set()
        self._loop.run_forever()
        self._loop.run_until_complete(self._loop.shutdown_asyncgens())
        self._loop.close()

    def start(self, timeout: float = 30.0) -> ServerThread:
        self._thread.start()
        if not self._started.wait(timeout):
            raise TimeoutError("policy server did not start")
        if self._error is not None:
            raise self._error
        return self

    @property
    def url(self) -> str:
        return self.server.url

    def stop(self, timeout: float = 10.0) -> None:
        if not self._thread.is_alive():
            return
        asyncio.run_coroutine_threadsafe(self.server.close(), self._loop).result(timeout)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout)

    def __enter__(self) -> ServerThread:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

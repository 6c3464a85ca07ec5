"""``RemotePolicy``: a policy served by ``plug-vla serve`` (or any openpi-protocol server), used in process.

It has what :class:`plug_vla.evaluation.evaluate.PolicyActor` touches on a ``VLAPolicy`` (``predict_action``,
``embodiment.cameras()``, ``head.horizon``), so evaluation runs unchanged against a server:
``plug-vla eval <policy_dir> ... --server ws://host:port``, or ``plug-vla eval --server ws://host:port`` with
no policy directory: then :class:`RemoteEmbodiment` (cameras, state and action keys, the command mapping),
the chunk size and the recipe's ``sim`` / ``eval`` sections come from the metadata frame, and no weights
are loaded in the simulator's process. The metadata frame is checked against the
local embodiment when one is given (the wrong policy behind a port is an error, not silent garbage), and
a dropped connection is re-opened and the request sent again (requests carry no server-side state).
"""

from __future__ import annotations

import inspect
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import websockets
from websockets.sync.client import ClientConnection, connect

from plug_vla.serve.protocol import DEFAULT_LIMITS, Limits, ProtocolError, packb, unpackb
from plug_vla.serve.server import ERROR_HEADER

log = logging.getLogger(__name__)


class RemoteError(RuntimeError):
    """The server refused a request or failed on it; ``type`` is its error type (``text`` for text replies)."""

    def __init__(self, kind: str, message: str, key: str | None = None) -> None:
        self.type, self.message, self.key = kind, message, key
        super().__init__(f"[{kind}] {key + ': ' if key else ''}{message}")


@dataclass(frozen=True)
class RemoteCamera:
    """The part of a CameraKey that evaluation uses (slot name, dataset key, (C, H, W))."""

    name: str
    key: str
    shape: tuple[int, ...]
    optional: bool = False


@dataclass(frozen=True)
class RemoteVector:
    key: str
    dim: int
    start: int = 0


class RemoteEmbodiment:
    """An embodiment view built from the server's metadata, for when no local policy directory exists."""

    def __init__(self, meta: Mapping[str, Any]) -> None:
        self.meta = dict(meta)
        shapes = meta.get("image_shapes", {})
        names = meta.get("camera_names") or meta.get("camera_keys", [])
        optional = set(meta.get("optional_cameras", []))
        self._cameras = [
            RemoteCamera(n, k, tuple(shapes.get(k, ())), k in optional)
            for n, k in zip(names, meta.get("camera_keys", []), strict=False)
        ]
        self._state = [RemoteVector(k, int(d)) for k, d in (meta.get("state_dims") or {}).items()]
        self._action = [
            RemoteVector(a["key"], int(a["dim"]), int(a.get("start", 0))) for a in meta.get("action_keys", [])
        ]

    @property
    def name(self) -> str:
        return str(self.meta.get("embodiment_class") or self.meta.get("embodiment", "remote"))

    def cameras(self) -> list[RemoteCamera]:
        return list(self._cameras)

    def state_keys(self) -> list[RemoteVector]:
        return list(self._state)

    def action_keys(self) -> list[RemoteVector]:
        return list(self._action)

    @property
    def raw_action_dim(self) -> int:
        return int(self.meta.get("action_dim", sum(a.dim for a in self._action)))

    @property
    def command(self) -> str:
        """How decoded actions become the simulator's command (the server's ``command`` entry)."""
        return str((self.meta.get("command") or {}).get("kind", "identity"))

    def to_command(self, actions: np.ndarray) -> np.ndarray:
        """``Embodiment.to_command`` from the metadata: the declared gripper dims mapped to -1 open /
        +1 close from their data's convention (libero_franka's), or the actions unchanged."""
        cmd = self.meta.get("command") or {}
        if cmd.get("kind") == "custom":
            from plug_vla.core.contracts import ContractError

            raise ContractError(
                f"the served embodiment {self.name} maps actions to commands with its own to_command; "
                "evaluate with its policy directory as well (plug-vla eval <dir> --server URL)"
            )
        if cmd.get("kind") != "grippers":
            return actions
        from plug_vla.embodiments.gripper import to_open_neg1_close_pos1

        out = np.array(actions, dtype=np.float32, copy=True)
        for g in cmd.get("grippers", []):
            i = int(g["index"])
            out[..., i] = to_open_neg1_close_pos1(out[..., i], g["convention"])
        return out


@dataclass
class RemoteHead:
    horizon: int


class RemotePolicy:
    """Synchronous client: ``predict_action(raw_obs, instruction) -> (H, raw_action_dim)`` over a websocket.

    ``embodiment``: the local embodiment the caller expects (checked against the server's metadata:
    camera keys, state keys and action dim must match); None uses the server's description.
    ``horizon``: the chunk length the caller plans with (``head.horizon``); None takes the server's.
    """

    def __init__(
        self,
        url: str,
        embodiment: Any = None,
        horizon: int | None = None,
        api_key: str | None = None,
        timeout: float = 30.0,
        retries: int = 3,
        retry_wait: float = 0.5,
        limits: Limits = DEFAULT_LIMITS,
    ) -> None:
        self.url = url if "://" in url else f"ws://{url}"
        self.api_key = api_key
        self.timeout = timeout
        self.retries = retries
        self.retry_wait = retry_wait
        self.limits = limits
        self.last_timing: dict[str, float] = {}
        self._ws: ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self._connect_retrying()
        self.embodiment = embodiment if embodiment is not None else RemoteEmbodiment(self.metadata)
        if embodiment is not None:
            self._check(embodiment)
        served = int(self.metadata.get("horizon", self.metadata.get("chunk_size", 0)) or 0)
        if horizon is not None and served and horizon != served:
            log.warning(
                "server at %s serves chunks of %d actions, the caller plans with %d",
                self.url,
                served,
                horizon,
            )
        self.head = RemoteHead(int(horizon or served or 1))

    # -- what the server says about its policy ---------------------------------------------------
    @property
    def recipe(self) -> dict[str, Any]:
        """The served policy's recipe sections an evaluation client follows (``sim``, ``eval``)."""
        return dict(self.metadata.get("recipe") or {})

    @property
    def checkpoint(self) -> str:
        """The served policy directory's or checkpoint's name (results are filed under it)."""
        return str(self.metadata.get("checkpoint") or "server")

    def require_description(self) -> None:
        """Refuse a server whose metadata cannot stand in for the policy directory (an openpi server,
        or a plug_vla server older than these keys), naming what is missing."""
        from plug_vla.core.config import ConfigError

        need = ("embodiment", "camera_keys", "image_shapes", "state_dims", "action_dim", "horizon", "command")
        missing = [k for k in need if k not in self.metadata]
        if missing:
            raise ConfigError(
                f"--server {self.url}: its metadata lacks {missing}, which evaluation without a policy "
                "directory reads; give the policy directory too (plug-vla eval <dir> --server URL)"
            )
        if self.embodiment.command == "custom":
            raise ConfigError(
                f"--server {self.url}: the served embodiment {self.embodiment.name} maps actions to "
                "commands with its own to_command; give the policy directory too (plug-vla eval <dir> "
                "--server URL)"
            )

    # -- connection ------------------------------------------------------------------------------
    def _connect(self) -> None:
        headers = {ERROR_HEADER: "msgpack"}
        if self.api_key:
            headers["Authorization"] = f"Api-Key {self.api_key}"
        ws = open_websocket(
            self.url,
            additional_headers=headers,
            open_timeout=self.timeout,
            max_size=2 * self.limits.max_frame_bytes,
        )
        try:
            first = ws.recv(timeout=self.timeout)
            meta = unpackb(first, self.limits)
        except Exception:
            ws.close()
            raise
        if self.metadata and _identity(meta) != _identity(self.metadata):
            ws.close()
            raise RemoteError(
                "changed",
                f"the server at {self.url} now serves another policy: "
                f"{_identity(meta)} (was {_identity(self.metadata)})",
            )
        self._ws, self.metadata = ws, meta

    def _connect_retrying(self) -> None:
        """Connect, waiting out a server that is still starting (refused connections) up to ``retries`` times."""
        for attempt in range(self.retries + 1):
            try:
                self._connect()
                return
            except OSError as e:
                if attempt >= self.retries:
                    raise ConnectionError(f"policy server {self.url}: cannot connect ({e})") from e
                time.sleep(self.retry_wait * (2**attempt))

    def _check(self, emb: Any) -> None:
        from plug_vla.core.contracts import ContractError

        m = self.metadata
        mine = {
            "camera_keys": [c.key for c in emb.cameras()],
            "state_keys": sorted({k.key for k in emb.state_keys()}),
            "action_dim": int(emb.raw_action_dim),
        }
        bad = [f"{k}: server {m.get(k)!r}, local {v!r}" for k, v in mine.items() if k in m and m[k] != v]
        if bad:
            raise ContractError(
                f"the policy served at {self.url} does not match the local embodiment "
                f"{getattr(emb, 'name', '?')}: " + "; ".join(bad)
            )

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- inference -------------------------------------------------------------------------------
    def _request(self, raw_obs: Mapping[str, Any], instruction: str) -> dict[str, Any]:
        keys = [c.key for c in self.embodiment.cameras()] + [k.key for k in self.embodiment.state_keys()]
        obs: dict[str, Any] = {}
        for k in dict.fromkeys(keys):
            if k in raw_obs:
                v = raw_obs[k]
                obs[k] = v if isinstance(v, np.ndarray) else np.asarray(v)
        obs["prompt"] = str(instruction)
        return obs

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """openpi's ``infer``: send one observation dict as is, return the reply dict."""
        frame = packb(dict(obs))
        for attempt in range(self.retries + 1):
            try:
                if self._ws is None:
                    self._connect()
                assert self._ws is not None
                self._ws.send(frame)
                reply = self._ws.recv(timeout=self.timeout)
                break
            except (websockets.ConnectionClosed, OSError) as e:
                self.close()
                if attempt >= self.retries:
                    raise ConnectionError(
                        f"policy server {self.url}: connection lost ({e}); {self.retries} reconnects failed"
                    ) from e
                log.warning("policy server %s: connection lost (%s); reconnecting", self.url, e)
                time.sleep(self.retry_wait * (2**attempt))
        if isinstance(
            reply, str
        ):  # openpi's servers (and ours, unless asked otherwise) report errors as text
            raise RemoteError("text", reply)
        try:
            out = unpackb(reply, self.limits)
        except ProtocolError as e:
            raise RemoteError("bad_reply", str(e)) from None
        err = out.get("error")
        if err is not None or out.get("ok") is False:
            err = err if isinstance(err, dict) else {"message": str(err)}
            raise RemoteError(str(err.get("type", "error")), str(err.get("message", "")), err.get("key"))
        self.last_timing = {k: float(v) for k, v in (out.get("server_timing") or {}).items()}
        return out

    def predict_action(self, raw_obs: Mapping[str, Any], instruction: str, **_: Any) -> np.ndarray:
        """One raw observation (dataset keys, no batch dim) -> (H, raw_action_dim) float32 actions."""
        out = self.infer(self._request(raw_obs, instruction))
        actions = out.get("actions")
        if not isinstance(actions, np.ndarray) or actions.ndim != 2:
            raise RemoteError("bad_reply", f"reply has no (H, D) 'actions' array: {type(actions).__name__}")
        dim = int(self.metadata.get("action_dim", actions.shape[1]))
        if actions.shape[1] != dim:
            raise RemoteError("bad_reply", f"actions of shape {actions.shape}, the server declared dim {dim}")
        return actions.astype(np.float32, copy=False)


def open_websocket(url: str, **kw: Any) -> ClientConnection:
    """A direct synchronous connection: no compression, no proxy (websockets >= 15 reads proxy settings from
    the environment), and websockets 17's ``legacy`` opt-in to a plain connection object."""
    params = inspect.signature(connect).parameters
    if "legacy" in params:
        kw["legacy"] = True
    if "proxy" in params:
        kw["proxy"] = None
    return connect(url, compression=None, **kw)


def _identity(meta: Mapping[str, Any]) -> tuple[Any, ...]:
    return (meta.get("embodiment"), meta.get("camera_keys"), meta.get("state_keys"), meta.get("action_dim"))

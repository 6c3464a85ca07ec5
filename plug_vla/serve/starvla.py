"""StarVLA's policy-server message format, so that StarVLA's own clients (its LIBERO client above all)
can drive ``plug-vla serve``.

Read from StarVLA (branch ``starVLA``, 3422b9f): ``deployment/model_server/tools/websocket_policy_server.py``,
``policy_wrapper.py`` and ``examples/LIBERO/eval_files/model2libero_interface.py``. The frames are the
same msgpack-numpy as openpi's; the messages differ:

- metadata on connect: ``{env, ckpt_path, action_chunk_size, available_unnorm_keys, default_unnorm_key,
  action_keys, state_keys}`` (the LIBERO client reads ``action_chunk_size``).
- request: ``{"examples": [{"image": [agentview, wrist] (uint8 HWC), "lang": str, "state"?}],
  "unnorm_key", "do_sample", "use_ddim", "num_ddim_steps"}``, optionally wrapped as ``{"type":
  "infer" | "predict_action" | "ping", "request_id", "payload": {...}}`` (no ``type``: infer; no
  ``payload``: the message itself).
- reply: ``{"status": "ok", "ok": True, "type": "inference_result", "request_id", "data": {"actions":
  (B, H, D)}}`` with actions unnormalized (StarVLA's wrapper unnormalizes server side); ping:
  ``{"status": "ok", "ok": True, "type": "ping", "request_id"}``; errors: ``{"status": "error", "ok":
  False, "type": "inference_result" | "unknown", "request_id", "error": {"message", ...}}``.

Images arrive as StarVLA's client sends them: rotated upright (its client turns LIBERO's renders by 180
degrees) and resized to the model's size (224 for Embodied-R1.5). The embodiment's ``encode_env`` rotates
frames that come from a simulator, so :func:`prepare_example` hands it the sim orientation; the model then
sees exactly the client's frame. Unlike StarVLA's server (which answers an exception inside its router
with a traceback text and closes the connection), every bad request gets the error reply and the
connection keeps serving. ``do_sample`` / ``use_ddim`` / ``num_ddim_steps`` are type-checked and
ignored: plug_vla heads sample as their config says (QwenOFT is deterministic anyway).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from plug_vla.serve.protocol import ProtocolError

MAX_EXAMPLES = 64
INFER_TYPES = ("infer", "predict_action")
WRAPPER_KEYS = ("type", "request_id", "payload")


def is_starvla(msg: Mapping[str, Any]) -> bool:
    """A StarVLA message: an ``examples`` list, or the ``type`` / ``payload`` wrapper (openpi observations
    never use these names: they are dataset keys, ``observation/...`` aliases and ``prompt``)."""
    return "examples" in msg or "payload" in msg or isinstance(msg.get("type"), str)


def unnorm_key_of(policy: Any, configured: str | None) -> str:
    """The one statistics set a plug_vla policy has, under the name StarVLA clients select it by:
    the configured name, else the embodiment's registry name."""
    if configured:
        return configured
    sel = getattr(policy.embodiment, "selected", None)
    return str(sel.name if sel is not None else policy.embodiment.name)


def metadata(policy: Any, ckpt_path: str | None, unnorm_key: str, full: bool) -> dict[str, Any]:
    """StarVLA's handshake keys. ``full``: its ``action_keys`` / ``state_keys`` too (names, as StarVLA's
    data config lists them); otherwise the server's own metadata keeps those two keys."""
    emb = policy.embodiment
    meta: dict[str, Any] = {
        "env": "plug_vla_policy_server",
        "ckpt_path": str(ckpt_path or ""),
        "action_chunk_size": int(policy.head.horizon),
        "available_unnorm_keys": [unnorm_key],
        "default_unnorm_key": unnorm_key,
    }
    if full:
        meta["action_keys"] = [k.slice_name for k in emb.action_keys()]
        meta["state_keys"] = [k.slice_name for k in emb.state_keys()]
    return meta


def route(msg: Mapping[str, Any]) -> tuple[str, str, Any]:
    """``(type, request_id, payload)`` as StarVLA's router reads them."""
    rid = msg.get("request_id", "default")
    if not isinstance(rid, str | int):
        raise ProtocolError("bad_request", f"request_id must be a string or int, got {type(rid).__name__}")
    mtype = msg.get("type", "infer")
    return str(mtype), str(rid), msg.get("payload", msg)


def ok_reply(request_id: str, actions: np.ndarray) -> dict[str, Any]:
    return {
        "status": "ok",
        "ok": True,
        "type": "inference_result",
        "request_id": request_id,
        "data": {"actions": np.ascontiguousarray(actions, dtype=np.float32)},
    }


def ping_reply(request_id: str) -> dict[str, Any]:
    return {"status": "ok", "ok": True, "type": "ping", "request_id": request_id}


def error_reply(
    request_id: str,
    message: str,
    kind: str = "bad_request",
    key: str | None = None,
    mtype: str = "inference_result",
) -> dict[str, Any]:
    """StarVLA's error form; ``error`` also carries plug_vla's machine-readable ``type`` and ``key``."""
    return {
        "status": "error",
        "ok": False,
        "type": mtype,
        "request_id": request_id,
        "error": {"message": message, "type": kind, "key": key},
    }


def check_payload(payload: Any, available: Sequence[str]) -> list[Any]:
    """The ``examples`` of an infer payload, after the request-level fields are checked."""
    if not isinstance(payload, dict):
        raise ProtocolError("bad_request", f"payload must be a map, got {type(payload).__name__}", "payload")
    ex = payload.get("examples")
    if not isinstance(ex, list) or not ex:
        raise ProtocolError(
            "missing_key", "send 'examples': a non-empty list of {image, lang} maps", "examples"
        )
    if len(ex) > MAX_EXAMPLES:
        raise ProtocolError("bad_request", f"{len(ex)} examples, at most {MAX_EXAMPLES}", "examples")
    key = payload.get("unnorm_key")
    if key is not None and key not in available:
        raise ProtocolError("bad_unnorm_key", f"unnorm_key={key!r} not in {list(available)}", "unnorm_key")
    for name, types in (("do_sample", (bool,)), ("use_ddim", (bool,)), ("num_ddim_steps", (int,))):
        v = payload.get(name)
        if v is not None and (not isinstance(v, types) or (name == "num_ddim_steps" and isinstance(v, bool))):
            raise ProtocolError(
                "bad_request", f"{name} must be {types[0].__name__}, got {type(v).__name__}", name
            )
    return ex


def prepare_example(spec: Any, example: Any, i: int) -> tuple[dict[str, np.ndarray], str]:
    """One StarVLA example -> ``(raw_obs, instruction)`` for ``policy.predict_action``.

    ``spec`` is the server's ObservationSpec (its image / vector checks). Images map to the embodiment's
    cameras in declared order (StarVLA's LIBERO client: [agentview, wrist]); ``state`` is used only when
    the embodiment reads one, and then required.
    """
    where = f"examples[{i}]"
    if not isinstance(example, dict):
        raise ProtocolError("bad_request", f"each example must be a map, got {type(example).__name__}", where)
    lang = example.get("lang")
    if not isinstance(lang, str):
        raise ProtocolError(
            "bad_prompt", f"'lang' must be a string, got {type(lang).__name__}", f"{where}/lang"
        )
    if len(lang) > spec.config.max_prompt_chars:
        raise ProtocolError("bad_prompt", f"'lang' of {len(lang)} chars", f"{where}/lang")
    images = example.get("image")
    cams = spec.cameras
    if not isinstance(images, list) or len(images) != len(cams):
        names = ", ".join(c.name for c in cams)
        got = f"{len(images)} images" if isinstance(images, list) else type(images).__name__
        raise ProtocolError("bad_request", f"'image' must be a list of {len(cams)} images ({names}), got {got}",
                            f"{where}/image")  # fmt: skip
    raw: dict[str, np.ndarray] = {}
    for j, (c, img) in enumerate(zip(cams, images, strict=True)):
        v = spec._image(f"{where}/image[{j}]", img, tuple(c.shape))
        hwc = tuple(v.shape) == (c.shape[1], c.shape[2], c.shape[0])
        if c.flip != c.flip_dataset:  # upright wire frame -> the orientation encode_env expects from a sim
            v = v[::-1, ::-1] if hwc else v[:, ::-1, ::-1]
        raw[c.key] = np.ascontiguousarray(v)
    if spec.state_dims:
        state = example.get("state")
        if state is None:
            dims = ", ".join(f"{k} ({d})" for k, d in spec.state_dims.items())
            raise ProtocolError(
                "missing_key", f"this policy reads the state {dims}: send 'state'", f"{where}/state"
            )
        if isinstance(state, np.ndarray) and state.ndim == 2 and state.shape[0] == 1:
            state = state[0]  # StarVLA examples hold (1, state_dim)
        (key, dim), *rest = spec.state_dims.items()
        if rest:
            raise ProtocolError(
                "bad_request", "StarVLA examples carry one state vector; this policy reads several"
            )
        raw[key] = spec._vector(f"{where}/state", state, dim)
    return raw, lang

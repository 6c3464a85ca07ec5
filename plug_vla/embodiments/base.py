"""The embodiment contract: dataset keys <-> typed model inputs, with mirrored transforms.

An embodiment is declared, not programmed: camera slots with their dataset keys, the vector keys
that make up the state and the action, each with its normalization and optional rotation / relative
transform. ``encode`` and ``decode`` run the same declarations forwards and backwards, so training
and deployment share one definition.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from torch import Tensor

from plug_vla.core.contracts import ActionChunk, ActionTarget, CameraSpec, ContractError, Observation, Schema
from plug_vla.embodiments.transforms import (
    ROT_DIMS,
    Normalizer,
    NormMode,
    RelativeMode,
    Rot6DLayout,
    RotationRepr,
    StatsError,
    from_model,
    to_model,
)


@dataclass(frozen=True)
class CameraKey:
    """A camera slot.

    ``flip`` rotates the image 180 degrees when it comes from the simulator or robot
    (``encode_env``): LIBERO renders upside down, while the LeRobot LIBERO datasets store upright
    frames. ``flip_dataset`` does the same for dataset batches (datasets recorded from raw renders).
    """

    name: str
    key: str
    shape: tuple[int, int, int]  # (C, H, W) as stored
    flip: bool = False
    optional: bool = False
    flip_dataset: bool = False


@dataclass(frozen=True)
class VectorKey:
    """One vector feature of the dataset (or a slice of one) that enters the state or the action.

    rotation: dims ``[rot_start, rot_start + ROT_DIMS[rotation])`` hold a rotation in that
    representation; the model sees it as 6D (continuous) and decode turns it back.
    relative_to: for actions, the state key subtracted before normalization and added back after
    decoding (relative actions); its slice starts at ``ref_start`` (default: ``start``).
    relative_mode: ``delta`` (differences; rotations as R_ref^T R) or ``se3`` (T_ref^-1 T: the
    position, the 3 dims before ``rot_start``, in the reference frame).
    skip_norm_dims: dims left unnormalized (e.g. a binary gripper already in {-1, 1}).
    fixed_range: the constant (lo, hi) mapped to [-1, 1] by ``norm="fixed"`` (a gripper in 0..100).
    stepwise: actions only: one set of stats per chunk step (relative offsets grow along the chunk).
    rot6d: which two vectors of the rotation matrix the model's 6D holds: ``columns`` (plug_vla's
    default) or ``rows`` (GalaxeaVLA / G0Tiny, pytorch3d's convention).
    """

    key: str
    dim: int
    norm: NormMode = "mean_std"
    start: int = 0  # slice of the dataset vector: [start, start + dim)
    rotation: RotationRepr | None = None
    rot_start: int = 0
    relative_to: str | None = None
    skip_norm_dims: tuple[int, ...] = ()
    stats_key: str | None = None  # stats under another name (defaults to ``key``)
    fixed_range: tuple[float, float] | None = None
    relative_mode: RelativeMode = "delta"
    ref_start: int | None = None
    stepwise: bool = False
    rot6d: Rot6DLayout = "columns"

    @property
    def model_dim(self) -> int:
        if self.rotation is None:
            return self.dim
        return self.dim - ROT_DIMS[self.rotation] + 6

    @property
    def slice_name(self) -> str:
        return f"{self.key}[{self.start}:{self.start + self.dim}]"

    def stats_tag(self, group: str) -> str:
        """Where this key's model-space stats live in a stats mapping (``group:key:start:dim``)."""
        return f"{group}:{self.stats_key or self.key}:{self.start}:{self.dim}"

    @property
    def needs_model_space_stats(self) -> bool:
        """Dataset stats (meta/stats.json) describe raw values; these keys change them before normalizing."""
        return self.rotation is not None or self.relative_to is not None or self.stepwise


@dataclass
class EmbodimentConfig:
    """Fields every embodiment understands (subclasses add their own)."""

    embodiment_id: int = 0
    pad_action_dim: int | None = None  # pad actions to a shared width for multi-embodiment training
    pad_state_dim: int | None = None
    allow_missing_cameras: bool = False
    instruction_key: str = "task"
    # (C, H, W) per camera slot, overriding the declared shape (another resolution, tiny tests)
    image_shapes: dict[str, list[int]] = field(default_factory=dict)
    # chunk length the data is prepared for; relative / stepwise stats are computed over such chunks
    horizon: int | None = None


class Embodiment:
    """Base class. Subclasses set ``Config`` and implement ``cameras``/``state_keys``/``action_keys``."""

    Config: ClassVar[type] = EmbodimentConfig
    fps: ClassVar[float | None] = None

    def __init__(self, config: Any, stats: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        self.config = config
        self._norms: dict[str, Normalizer] | None = None
        self.stats: dict[str, dict[str, list[float]]] | None = None
        self._check_declarations()
        if stats is not None:
            self.set_stats(stats)

    # -- declarations (override) ---------------------------------------------------------------
    def cameras(self) -> Sequence[CameraKey]:
        raise NotImplementedError

    def state_keys(self) -> Sequence[VectorKey]:
        raise NotImplementedError

    def action_keys(self) -> Sequence[VectorKey]:
        raise NotImplementedError

    def grippers(self) -> Sequence[Any]:
        """Gripper dims and the convention their data follows (``gripper.GripperDecl``); ``plug-vla data
        validate`` checks each against the stored values. Default: none declared."""
        return ()

    def to_command(self, actions: np.ndarray) -> np.ndarray:
        """Decoded actions (dataset layout) -> the robot's / simulator's command convention, applied by
        evaluation. Identity unless the data's convention differs from the command (libero_franka)."""
        return actions

    def derived_keys(self) -> dict[str, Callable[[Mapping[str, Tensor]], Tensor]]:
        """Vector keys computed from other keys (e.g. an EEF pose from joints by forward kinematics).

        key -> fn(batch of raw tensors) -> (..., width). They are not read from datasets; ``encode``,
        ``encode_env`` and the stats computation derive them, so training and deployment agree.
        """
        return {}

    def derive(self, batch: Mapping[str, Any]) -> Mapping[str, Any]:
        fns = self.derived_keys()
        if not fns:
            return batch
        out = dict(batch)
        for key, fn in fns.items():
            if key not in out:
                out[key] = fn(out)
        return out

    def cam(self, name: str, key: str, shape: Sequence[int], **kw: Any) -> CameraKey:
        """A CameraKey whose shape ``config.image_shapes[name]`` may override (for subclasses)."""
        over = (getattr(self.config, "image_shapes", None) or {}).get(name)
        return CameraKey(name, key, tuple(int(v) for v in (over or shape)), **kw)  # type: ignore[arg-type]

    def _check_declarations(self) -> None:
        """Declaration errors surface when the embodiment is built, not at the first batch."""
        for c in self.cameras():
            if len(c.shape) != 3:
                raise ContractError(f"{self.name}: camera {c.name!r} shape {list(c.shape)} is not (C, H, W)")
            if c.shape[0] not in (1, 3, 4) and c.shape[2] in (1, 3, 4):
                raise ContractError(
                    f"{self.name}: camera {c.name!r} shape {list(c.shape)} looks like (H, W, C), the order "
                    "LeRobot's info.json and `plug-vla data inspect` show; embodiment shapes are (C, H, W): "
                    f"write {[c.shape[2], c.shape[0], c.shape[1]]}"
                )
        state = {k.key for k in self.state_keys()}
        for group, keys in (("state", self.state_keys()), ("action", self.action_keys())):
            for vk in keys:
                where = f"{self.name}: {group} key {vk.slice_name}"
                if vk.rotation is not None and not (0 <= vk.rot_start <= vk.dim - ROT_DIMS[vk.rotation]):
                    raise ContractError(
                        f"{where}: rotation {vk.rotation} at {vk.rot_start} does not fit {vk.dim} dims"
                    )
                if vk.norm in ("fixed", "fixed_galaxea") and vk.fixed_range is None:
                    raise ContractError(f"{where}: norm {vk.norm!r} needs fixed_range=(lo, hi)")
                if any(not 0 <= d < vk.model_dim for d in vk.skip_norm_dims):
                    raise ContractError(
                        f"{where}: skip_norm_dims {vk.skip_norm_dims} outside 0..{vk.model_dim - 1}"
                    )
                if group == "state" and (vk.relative_to is not None or vk.stepwise):
                    raise ContractError(f"{where}: relative_to / stepwise apply to action keys only")
                if vk.relative_to is not None:
                    if vk.relative_to not in state:
                        raise ContractError(
                            f"{where}: relative_to {vk.relative_to!r} is not a state key ({sorted(state)}); "
                            "decode needs it from the robot's observation"
                        )
                    if vk.relative_mode == "se3" and (vk.rotation is None or vk.rot_start < 3):
                        raise ContractError(
                            f"{where}: relative_mode 'se3' needs a rotation after 3 position dims"
                        )

    # -- derived ---------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return type(self).__name__

    @property
    def raw_action_dim(self) -> int:
        return sum(k.dim for k in self.action_keys())

    @property
    def raw_state_dim(self) -> int:
        return sum(k.dim for k in self.state_keys())

    @property
    def model_state_dim(self) -> int:
        d = sum(k.model_dim for k in self.state_keys())
        return max(d, self.config.pad_state_dim or 0)

    @property
    def model_action_dim(self) -> int:
        d = sum(k.model_dim for k in self.action_keys())
        return max(d, self.config.pad_action_dim or 0)

    @property
    def schema(self) -> Schema:
        cams = tuple(
            CameraSpec(
                c.name,
                c.key,
                tuple(c.shape),  # type: ignore[arg-type]
                c.optional or self.config.allow_missing_cameras,
            )
            for c in self.cameras()
        )
        return Schema(cams, self.model_state_dim, self.model_action_dim, self.config.embodiment_id)

    def dataset_keys(self) -> list[str]:
        """The keys read from a dataset row or a robot observation (derived keys excluded)."""
        return [c.key for c in self.cameras()] + self.vector_keys()

    def vector_keys(self) -> list[str]:
        """Dataset columns the state and action read (what stats and validation look at)."""
        derived = set(self.derived_keys())
        return sorted({k.key for k in (*self.state_keys(), *self.action_keys())} - derived)

    def delta_timestamps(self, fps: float, horizon: int) -> dict[str, list[float]]:
        """Ask LeRobotDataset for H future actions per sample (action chunking)."""
        return {k: [i / fps for i in range(horizon)] for k in sorted({a.key for a in self.action_keys()})}

    # -- stats -----------------------------------------------------------------------------------
    def set_stats(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Install normalization stats (LeRobot ``meta/stats.json`` layout); rejects NaN / zero variance."""
        norms: dict[str, Normalizer] = {}
        kept: dict[str, dict[str, list[float]]] = {}
        declared = [("state", k) for k in self.state_keys()] + [("action", k) for k in self.action_keys()]
        for group, vk in declared:
            st = self._stats_for(vk, stats, group)
            name = f"{group}:{vk.slice_name}"
            try:
                norms[name] = Normalizer(name, vk.norm, st, vk.model_dim, vk.skip_norm_dims, vk.fixed_range)
            except StatsError as e:
                raise StatsError(f"{self.name}: {e}") from None
            if st is not None:
                kept[vk.stats_tag(group)] = {k: np.asarray(v).tolist() for k, v in st.items()}
        self._norms = norms
        self.stats = kept

    def _stats_for(self, vk: VectorKey, stats: Mapping[str, Mapping[str, Any]], group: str) -> dict | None:
        """Stats of one declared vector key in model space (after slicing, 6D and relative transforms)."""
        if vk.norm in ("identity", "fixed", "fixed_galaxea"):
            return None
        tag = vk.stats_tag(group)
        if tag in stats:  # already in model space (a saved policy directory, model_space_stats)
            return {k: np.asarray(v, dtype=np.float64) for k, v in stats[tag].items() if k != "count"}
        skey = vk.stats_key or vk.key
        if vk.needs_model_space_stats:
            raise StatsError(
                f"{self.name}: key {vk.key!r} needs model-space stats (rotation / relative / stepwise "
                "transforms); "
                "compute them with plug_vla.data.stats.model_space_stats"
            )
        if skey not in stats:
            raise StatsError(f"{self.name}: no stats for key {skey!r}; have {sorted(stats)}")
        raw = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in stats[skey].items() if k != "count"}
        return {k: v[vk.start : vk.start + vk.dim] for k, v in raw.items() if v.shape[0] >= vk.start + vk.dim}

    def require_stats(self) -> dict[str, Normalizer]:
        if self._norms is None:
            raise StatsError(
                f"{self.name}: normalization stats were never set (set_stats / policy directory)"
            )
        return self._norms

    # -- transforms ------------------------------------------------------------------------------
    def to_model_space(self, vk: VectorKey, x: Tensor, ref_raw: Tensor | None = None) -> Tensor:
        """Raw dataset vector (full key width) -> this key's model-space values before normalization.

        ``ref_raw`` is the full raw vector of ``vk.relative_to`` (the state), broadcast over a chunk.
        One definition serves ``encode`` and the stats computation, so the two cannot disagree.
        """
        x = x.float()
        if x.shape[-1] < vk.start + vk.dim:
            raise ContractError(
                f"{self.name}: key {vk.key!r} has {x.shape[-1]} dims, declared slice needs "
                f"{vk.start + vk.dim}"
            )
        x = x[..., vk.start : vk.start + vk.dim]
        ref = None if vk.relative_to is None or ref_raw is None else self._ref_slice(vk, ref_raw, x.ndim)
        return to_model(x, vk.rotation, vk.rot_start, ref, vk.relative_mode, vk.rot6d)

    def from_model_space(self, vk: VectorKey, m: Tensor, ref_raw: Tensor | None = None) -> Tensor:
        """Inverse of :meth:`to_model_space` (unnormalized model values -> raw dataset slice)."""
        ref = None
        if vk.relative_to is not None:
            if ref_raw is None:
                raise ContractError(
                    f"{self.name}: decoding relative action {vk.key!r} needs state {vk.relative_to!r}"
                )
            ref = self._ref_slice(vk, ref_raw, m.ndim)
        return from_model(m, vk.rotation, vk.rot_start, ref, vk.relative_mode, vk.rot6d)

    def _ref_slice(self, vk: VectorKey, ref_raw: Tensor, ndim: int) -> Tensor:
        s = vk.start if vk.ref_start is None else vk.ref_start
        ref = torch.as_tensor(ref_raw).float()
        if ref.shape[-1] < s + vk.dim:
            raise ContractError(
                f"{self.name}: state {vk.relative_to!r} has {ref.shape[-1]} dims; relative action "
                f"{vk.slice_name} needs [{s}:{s + vk.dim}]"
            )
        ref = ref[..., s : s + vk.dim]
        while ref.ndim < ndim:  # (B, D) state against a (B, H, D) chunk
            ref = ref.unsqueeze(-2)
        return ref

    def _vector(
        self,
        group: str,
        keys: Sequence[VectorKey],
        raw: Mapping[str, Tensor],
        normalize: bool,
        state_raw: Mapping[str, Tensor] | None = None,
    ) -> Tensor:
        parts = []
        norms = self.require_stats() if normalize else {}
        for vk in keys:
            if vk.key not in raw:
                raise ContractError(
                    f"{self.name}: missing dataset key {vk.key!r} ({group}); have {sorted(raw)}"
                )
            ref = None
            if vk.relative_to is not None:
                if state_raw is None or vk.relative_to not in state_raw:
                    raise ContractError(
                        f"{self.name}: relative action {vk.key!r} needs state {vk.relative_to!r}"
                    )
                ref = state_raw[vk.relative_to]
            x = self.to_model_space(vk, torch.as_tensor(raw[vk.key]), ref)
            if normalize:
                x = norms[f"{group}:{vk.slice_name}"](x)
            parts.append(x)
        return torch.cat(parts, -1)

    def normalize_actions(self, raw_actions: Mapping[str, Tensor], state_raw: Mapping[str, Tensor]) -> Tensor:
        """Raw action chunks (N, H, D_key) per key -> model-space normalized (N, H, D), padded.

        The same transform ``encode`` applies to training targets, for heads that fit on chunks (FAST).
        """
        acts = {k: torch.as_tensor(v).float() for k, v in raw_actions.items()}
        refs = {k: torch.as_tensor(v).float() for k, v in state_raw.items()}
        return self._pad(
            self._vector("action", self.action_keys(), acts, True, refs), self.config.pad_action_dim
        )

    def _pad(self, x: Tensor, width: int | None) -> Tensor:
        if width is None or x.shape[-1] >= width:
            return x
        return torch.nn.functional.pad(x, (0, width - x.shape[-1]))

    def _images(
        self, raw: Mapping[str, Any], batch: int, device: torch.device, from_env: bool = False
    ) -> tuple[dict, dict]:
        images, masks = {}, {}
        for c in self.cameras():
            if c.key not in raw:
                if c.optional or self.config.allow_missing_cameras:
                    images[c.name] = torch.zeros((batch, *c.shape), dtype=torch.uint8, device=device)
                    masks[c.name] = torch.zeros(batch, dtype=torch.bool, device=device)
                    continue
                raise ContractError(
                    f"{self.name}: missing camera key {c.key!r} (slot {c.name!r}); have "
                    f"{sorted(k for k in raw if 'image' in k) or sorted(raw)}"
                )
            img = torch.as_tensor(raw[c.key])
            if img.dtype != torch.uint8:  # lerobot decodes video to float in [0, 1]
                img = (img.float() * 255.0).round_().clamp_(0, 255).to(torch.uint8)
            if img.ndim == 3:
                img = img.unsqueeze(0)
            if img.shape[-1] == 3 and img.shape[1] != 3:  # HWC from a simulator
                img = img.permute(0, 3, 1, 2)
            if (c.flip and from_env) or (c.flip_dataset and not from_env):
                img = img.flip(-1, -2)
            if tuple(img.shape[1:]) != tuple(c.shape):
                raise ContractError(
                    f"{self.name}: camera {c.name!r} ({c.key}) expected (C,H,W)={tuple(c.shape)}, "
                    f"got {tuple(img.shape[1:])}"
                )
            images[c.name] = img.contiguous()
            masks[c.name] = torch.ones(img.shape[0], dtype=torch.bool, device=img.device)
        return images, masks

    def encode(
        self, batch: Mapping[str, Any], *, with_target: bool = True, _from_env: bool = False
    ) -> tuple[Observation, ActionTarget | None]:
        """A collated batch of dataset rows -> (Observation, ActionTarget)."""
        batch = self.derive(batch)
        refs = {k.key for k in self.state_keys()}
        refs |= {a.relative_to for a in self.action_keys() if a.relative_to}
        # LeRobot stores 1-wide features as scalars: (B,) rows, (B, H) chunks; give them their dim back
        state_raw = {k: _vec(batch[k], 2) for k in refs if k in batch}
        if self.state_keys():
            state = self._vector("state", self.state_keys(), state_raw, True)
        else:  # a policy that reads no state (StarVLA's QwenOFT): (B, 0)
            state = torch.zeros((_batch_of(batch, self.cameras(), self.config.instruction_key), 0))
        state = self._pad(state, self.config.pad_state_dim)
        b = state.shape[0]
        images, masks = self._images(batch, b, state.device, from_env=_from_env)
        instr = batch.get(self.config.instruction_key, [""] * b)
        instr = (instr,) if isinstance(instr, str) else tuple(str(s) for s in instr)
        emb = torch.full((b,), self.config.embodiment_id, dtype=torch.long)
        ep = batch.get("episode_index")
        ep_t = None if ep is None else torch.as_tensor(ep).view(-1)
        obs = Observation(images, masks, state, instr, emb, ep_t)
        if not with_target:
            return obs, None
        raw_actions = {}
        for k in self.action_keys():
            if k.key not in batch:
                raise ContractError(f"{self.name}: missing action key {k.key!r}; have {sorted(batch)}")
            chunked = f"{k.key}_is_pad" in batch
            a = _vec(batch[k.key], 3 if chunked else 2)
            raw_actions[k.key] = a if chunked else a.unsqueeze(1)  # (B, D) -> one-step chunk
        actions = self._vector("action", self.action_keys(), raw_actions, True, state_raw)
        real = actions.shape[-1]
        actions = self._pad(actions, self.config.pad_action_dim)
        pads = [batch[f"{k.key}_is_pad"] for k in self.action_keys() if f"{k.key}_is_pad" in batch]
        is_pad = torch.as_tensor(pads[0]).bool() if pads else torch.zeros(actions.shape[:2], dtype=torch.bool)
        dim_mask = torch.zeros(b, actions.shape[-1], dtype=torch.bool)
        dim_mask[:, :real] = True
        return obs, ActionTarget(actions, is_pad, dim_mask)

    def encode_env(self, obs: Mapping[str, Any], instruction: str) -> Observation:
        """One raw simulator / robot observation (dataset keys, no batch dim) -> Observation (B=1)."""
        return self.encode_env_batch([obs], [instruction])

    def encode_env_batch(self, obs: Sequence[Mapping[str, Any]], instructions: Sequence[str]) -> Observation:
        """Raw observations (same keys and shapes, no batch dim) -> one Observation of B = len(obs)
        rows: a server's requests that arrive together (``np.stack`` refuses differing shapes)."""
        used = set(self.dataset_keys())
        batch: dict[str, Any] = {
            k: torch.as_tensor(np.stack([np.ascontiguousarray(np.asarray(o[k])) for o in obs]))
            for k in obs[0]
            if k in used
        }
        batch[self.config.instruction_key] = [str(s) for s in instructions]
        o, _ = self.encode(batch, with_target=False, _from_env=True)
        return o

    def decode(self, chunk: ActionChunk, state_raw: Mapping[str, Any] | None = None) -> np.ndarray:
        """Model-space chunk (B, H, D) -> raw actions (B, H, raw_action_dim) in the dataset's layout."""
        x = chunk.actions.detach().float().cpu()
        norms = self.require_stats()
        out, i = [], 0
        st: dict[str, Any] = {k: _vec(np.asarray(v), 2).float() for k, v in (state_raw or {}).items()}
        need = {vk.relative_to for vk in self.action_keys() if vk.relative_to} - set(st)
        if need & set(self.derived_keys()):  # actions relative to a derived state (an FK pose)
            st = dict(self.derive(st))
        for vk in self.action_keys():
            part = x[..., i : i + vk.model_dim]
            i += vk.model_dim
            if chunk.normalized:
                part = norms[f"action:{vk.slice_name}"].inverse(part)
            out.append(self.from_model_space(vk, part, st.get(vk.relative_to) if vk.relative_to else None))
        return torch.cat(out, -1).numpy()

    # -- (de)serialization -------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "cameras": [c.__dict__ | {"shape": list(c.shape)} for c in self.cameras()],
            "state": [k.__dict__ for k in self.state_keys()],
            "action": [k.__dict__ for k in self.action_keys()],
            "schema": {"state_dim": self.model_state_dim, "action_dim": self.model_action_dim},
        }

    def stats_json(self) -> str:
        if self.stats is None:
            raise StatsError(f"{self.name}: no stats to save")
        return json.dumps(self.stats, indent=1)


def _batch_of(batch: Mapping[str, Any], cameras: Sequence[CameraKey], instruction_key: str) -> int:
    """Batch size without a state vector: a camera's leading dim (4-D images), else the instructions."""
    for c in cameras:
        if c.key in batch:
            img = torch.as_tensor(batch[c.key])
            return int(img.shape[0]) if img.ndim == 4 else 1
    instr = batch.get(instruction_key, [""])
    return 1 if isinstance(instr, str) else len(instr)


def _vec(x: Any, ndim: int) -> Tensor:
    """A feature as (B, D) rows or (B, H, D) chunks; scalar features (one fewer dim) get D = 1."""
    t = torch.as_tensor(x)
    return t.unsqueeze(-1) if t.ndim == ndim - 1 else t


@dataclass
class EefFromJoints:
    """An end-effector pose state derived from the joint state by forward kinematics (pinocchio).

    urdf: ``panda`` / ``so100`` / ``so101`` (example-robot-data) or a URDF path; frame: the link
    whose pose is the EEF; joint_dims: the state dims holding the chain's joints, in the URDF's
    joint order (``joint_names`` picks joints otherwise); scale: dataset units -> radians (pi/180
    for degrees). The pose (xyz + rotation, the model sees 6D) becomes one more state key.
    """

    frame: str
    urdf: str = "panda"
    joint_dims: list[int] | None = None
    joint_names: list[str] | None = None
    scale: float = 1.0
    rotation: RotationRepr = "quat_xyzw"
    key: str = "observation.eef_pose"
    norm: NormMode = "mean_std"


@dataclass
class JointSpaceConfig(EmbodimentConfig):
    """A joint-position robot as LeRobot records it: one state vector, one action vector, N cameras."""

    camera_names: list[str] = field(default_factory=list)
    image_prefix: str = "observation.images."
    image_shape: tuple[int, int, int] = (3, 480, 640)
    state_key: str = "observation.state"
    action_key: str = "action"
    norm: NormMode = "mean_std"
    relative_actions: bool = False  # joint targets as offsets from the current joints (not grippers)
    eef_from_joints: EefFromJoints | None = None  # add an FK-derived EEF pose to the state


class JointSpaceEmbodiment(Embodiment):
    """Shared declaration of ALOHA / SO-100 / Koch: subclasses set ``dof`` and ``gripper_dims``."""

    Config: ClassVar[type] = JointSpaceConfig
    dof: ClassVar[int] = 0
    gripper_dims: ClassVar[tuple[int, ...]] = ()

    def cameras(self) -> Sequence[CameraKey]:
        c = self.config
        return [self.cam(n, f"{c.image_prefix}{n}", c.image_shape) for n in c.camera_names]

    def state_keys(self) -> Sequence[VectorKey]:
        keys = [VectorKey(self.config.state_key, self.dof, self.config.norm)]
        e = self.config.eef_from_joints
        if e is not None:
            keys.append(VectorKey(e.key, 3 + ROT_DIMS[e.rotation], e.norm, rotation=e.rotation, rot_start=3))
        return keys

    def derived_keys(self) -> dict[str, Callable[[Mapping[str, Tensor]], Tensor]]:
        e = self.config.eef_from_joints
        if e is None:
            return {}
        kin = getattr(self, "_kin", None)
        if kin is None:
            from plug_vla.embodiments.kinematics import Kinematics, urdf_path

            kin = self._kin = Kinematics(urdf_path(e.urdf), e.frame, e.joint_names)
        dims = list(e.joint_dims) if e.joint_dims is not None else list(range(kin.dof))
        key = self.config.state_key

        def eef(batch: Mapping[str, Tensor]) -> Tensor:
            q = torch.as_tensor(batch[key]).double()[..., dims] * e.scale
            return torch.as_tensor(kin.eef_pose(q.numpy(), e.rotation), dtype=torch.float32)

        return {e.key: eef}

    def action_keys(self) -> Sequence[VectorKey]:
        """Contiguous runs of arm joints (relative if asked) and grippers (always absolute)."""
        c = self.config
        if not c.relative_actions:
            return [VectorKey(c.action_key, self.dof, c.norm)]
        keys, start = [], 0
        for d in range(1, self.dof + 1):
            if d == self.dof or (d in self.gripper_dims) != (start in self.gripper_dims):
                grip = start in self.gripper_dims
                keys.append(
                    VectorKey(
                        c.action_key,
                        d - start,
                        c.norm,
                        start=start,
                        relative_to=None if grip else c.state_key,
                        stepwise=False,
                    )
                )
                start = d
        return keys


@dataclass
class DeclaredConfig(EmbodimentConfig):
    """An embodiment given entirely by data (the ``custom`` embodiment and tests use this)."""

    cameras: list[dict[str, Any]] = field(default_factory=list)
    state: list[dict[str, Any]] = field(default_factory=list)
    action: list[dict[str, Any]] = field(default_factory=list)


NORM_ALIASES: dict[str, str] = {
    "mean/std": "mean_std",
    "z-score": "mean_std",
    "min/max": "min_max",
    "q01/q99": "q01_q99",
    "none": "identity",
}


def camera_keys(items: Sequence[Mapping[str, Any]], where: str = "cameras") -> list[CameraKey]:
    """Camera declarations from plain data (YAML); unknown fields name the entry and the field."""
    from plug_vla.core.config import bind

    return [bind(CameraKey, c, where=f"{where}[{i}]") for i, c in enumerate(items)]


def vector_keys(items: Sequence[Mapping[str, Any]], where: str = "keys") -> list[VectorKey]:
    """Vector declarations from plain data; ``norm: "0/100"`` (GalaxeaVLA style) means fixed range 0..100."""
    from plug_vla.core.config import ConfigError, bind

    out = []
    for i, v in enumerate(items):
        v = dict(v)
        norm = str(v.get("norm", "mean_std"))
        norm = NORM_ALIASES.get(norm, norm)
        if "/" in norm:
            try:
                lo, hi = (float(t) for t in norm.split("/"))
            except ValueError:
                raise ConfigError(f"{where}[{i}].norm: {v['norm']!r} is neither a mode nor 'lo/hi'") from None
            v["fixed_range"], norm = [lo, hi], "fixed"
        v["norm"] = norm
        out.append(bind(VectorKey, v, where=f"{where}[{i}]"))
    return out


GripperMode = Literal["binary", "continuous"]

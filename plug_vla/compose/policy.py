"""VLAPolicy: the one LightningModule. Backbone, head and embodiment arrive by injection.

A saved policy is a directory (``save_policy_dir``): safetensors weights, the resolved config,
model-space normalization stats, the embodiment schema, component assets (tokenizers) and a sha256
manifest. Every consumer (eval, serve, resume-free fine-tuning) loads only that directory.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from plug_vla.backbones.base import Backbone
from plug_vla.compose.components import build_components
from plug_vla.core.contracts import ActionChunk, ActionTarget, Observation, split_cotrain_batch
from plug_vla.core.io import IntegrityError, atomic_dir, verify_manifest
from plug_vla.embodiments.base import Embodiment
from plug_vla.heads.base import Head

log = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
# the key of a training checkpoint holding what a policy directory adds to the weights and configs
CKPT_KEY = "plug_vla_policy"


@dataclass
class OptimConfig:
    """Optimizer and schedule. Per-module learning rates as StarVLA's recipes set them."""

    lr: float = 1e-4  # base rate (anything not backbone/head)
    backbone_lr: float | None = None  # defaults to lr
    head_lr: float | None = None  # defaults to lr
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    schedule: Literal["constant", "cosine", "linear"] = "cosine"
    warmup_steps: int = 0
    min_lr_ratio: float = 0.1
    total_steps: int | None = None  # set from the trainer's max_steps when omitted
    nonfinite: Literal["skip", "stop"] = "skip"  # what a NaN/Inf loss does to the step


@dataclass
class PolicyMeta:
    """Component names and configs, enough to rebuild the policy from its directory."""

    backbone: dict[str, Any]
    head: dict[str, Any]
    embodiment: dict[str, Any]
    recipe: dict[str, Any] = field(default_factory=dict)


class NonFiniteLossError(FloatingPointError):
    pass


class VLAPolicy(L.LightningModule):
    def __init__(
        self,
        backbone: Backbone,
        head: Head,
        embodiment: Embodiment,
        optim: OptimConfig | None = None,
        meta: PolicyMeta | None = None,
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.head = head
        self.embodiment = embodiment
        self.optim = optim or OptimConfig()
        self.meta = meta
        self.skipped_steps: list[dict[str, Any]] = []
        self.checkpoint_info: dict[str, Any] | None = None  # set when loaded from a checkpoint
        self._last_episodes: list[int] = []
        # plain data only: checkpoints must load with torch.load(weights_only=True)
        self.save_hyperparameters(
            {
                "optim": dataclasses.asdict(self.optim),
                "meta": dataclasses.asdict(meta) if meta is not None else None,
            }
        )

    # -- core ------------------------------------------------------------------------------------
    def encode(self, batch: dict[str, Any]) -> tuple[Observation, ActionTarget]:
        obs, target = self.embodiment.encode(batch)
        assert target is not None
        return obs.to(self.device), target.to(self.device)

    def compute_loss(self, obs: Observation, target: ActionTarget) -> tuple[Tensor, dict[str, Tensor]]:
        features = self.backbone.encode(obs, want_layer_kv=self.head.wants_layer_kv)
        out = self.head.loss(features, obs, target)
        return out.loss, out.metrics

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor | None:
        vla_batch, vlm_batch = split_cotrain_batch(batch)
        obs, target = self.encode(vla_batch)
        self._last_episodes = [] if obs.episode_index is None else sorted(set(obs.episode_index.tolist()))
        loss, metrics = self.compute_loss(obs, target)
        if vlm_batch is not None:  # VLM co-training: loss = action loss + loss_scale * VLM loss (StarVLA)
            vlm_loss = self.backbone.vlm_loss(
                vlm_batch["image"], list(vlm_batch["prompt"]), list(vlm_batch["answer"])
            )
            metrics = {**metrics, "vla_loss": loss.detach(), "vlm_loss": vlm_loss.detach()}
            loss = loss + float(vlm_batch["loss_scale"]) * vlm_loss
        if not torch.isfinite(loss):
            eps = self._last_episodes
            rec = {"step": int(self.global_step) + 1, "loss": float(loss.detach()), "episodes": eps}
            log.warning(
                "non-finite loss at step %d (episodes %s): %s", rec["step"], eps, self.optim.nonfinite
            )
            self.skipped_steps.append(rec)
            if self.optim.nonfinite == "stop":
                raise NonFiniteLossError(
                    f"non-finite loss {rec['loss']} at step {rec['step']}, episodes {eps}"
                )
            return None  # Lightning skips the optimizer step
        bs = obs.batch_size
        self.log("train/loss", loss, prog_bar=True, batch_size=bs)
        for k, v in metrics.items():
            self.log(f"train/{k}", v, batch_size=bs)
        return loss

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor:
        obs, target = self.encode(batch)
        loss, _ = self.compute_loss(obs, target)
        self.log("val/loss", loss, prog_bar=True, batch_size=obs.batch_size, sync_dist=True)
        return loss

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        bad = [
            n for n, p in self.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()
        ]
        if bad:
            step, eps = int(self.global_step) + 1, self._last_episodes
            log.warning(
                "non-finite gradient at step %d (episodes %s) in %s: %s",
                step,
                eps,
                bad[:3],
                self.optim.nonfinite,
            )
            self.skipped_steps.append({"step": step, "grad": bad[:3], "episodes": eps})
            if self.optim.nonfinite == "stop":
                raise NonFiniteLossError(f"non-finite gradients at step {step}, episodes {eps}: {bad[:3]}")
            optimizer.zero_grad(set_to_none=True)  # no update from this batch

    # -- optimisation ------------------------------------------------------------------------------
    def configure_optimizers(self) -> Any:
        o = self.optim
        groups: dict[str, list[Tensor]] = {"backbone": [], "head": []}
        for n, p in self.named_parameters():
            if p.requires_grad:
                groups["backbone" if n.startswith("backbone.") else "head"].append(p)
        lrs = {"backbone": o.backbone_lr or o.lr, "head": o.head_lr or o.lr}
        params = [{"params": ps, "lr": lrs[k], "name": k} for k, ps in groups.items() if ps]
        opt = torch.optim.AdamW(params, lr=o.lr, betas=o.betas, eps=o.eps, weight_decay=o.weight_decay)
        total = o.total_steps or self._schedule_steps()
        total = max(int(total), 1)

        def factor(step: int) -> float:
            if o.warmup_steps and step < o.warmup_steps:
                return (step + 1) / o.warmup_steps
            if o.schedule == "constant":
                return 1.0
            frac = min(1.0, (step - o.warmup_steps) / max(1, total - o.warmup_steps))
            if o.schedule == "linear":
                return 1.0 - (1.0 - o.min_lr_ratio) * frac
            return o.min_lr_ratio + (1.0 - o.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def _schedule_steps(self) -> int:
        """Optimizer steps the schedule spans: max_steps, or epochs x batches / accumulation when
        training runs by epochs (max_steps = -1), as Lightning estimates it."""
        if self._trainer is None:
            return 1
        if self.trainer.max_steps and self.trainer.max_steps > 0:
            return int(self.trainer.max_steps)
        est = self.trainer.estimated_stepping_batches
        return int(est) if math.isfinite(est) else 1

    # -- inference ---------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_chunk(self, obs: Observation, **sample_kwargs: Any) -> ActionChunk:
        """Observation (normalized) -> normalized ActionChunk. The backbone runs once per call."""
        obs = obs.to(self.device)
        features = self.backbone.encode(obs, want_layer_kv=self.head.wants_layer_kv)
        return self.head.sample(features, obs, **sample_kwargs)

    @torch.no_grad()
    def predict_action(self, raw_obs: dict[str, Any], instruction: str, **sample_kwargs: Any) -> np.ndarray:
        """One raw observation (dataset keys, no batch dim) -> (H, raw_action_dim) actions."""
        was_training = self.training
        if was_training:  # eval() walks every submodule: ~2 ms per call for an 8B policy
            self.eval()
        obs = self.embodiment.encode_env(raw_obs, instruction)
        chunk = self.predict_chunk(obs, **sample_kwargs)
        state_raw = {
            k.key: np.asarray(raw_obs[k.key])[None] for k in self.embodiment.state_keys() if k.key in raw_obs
        }
        out = self.embodiment.decode(chunk, state_raw)[0]
        if was_training:
            self.train()
        return out

    @torch.no_grad()
    def predict_actions(
        self,
        raw_obs: Sequence[Mapping[str, Any]],
        instructions: Sequence[str],
        generators: Sequence[torch.Generator | None] | None = None,
        **sample_kwargs: Any,
    ) -> list[np.ndarray]:
        """Several raw observations (same keys and shapes, no batch dim) -> one (H, raw_action_dim)
        chunk each, from ONE forward pass: a server's requests that arrive together.

        Row i is what ``predict_action(raw_obs[i], instructions[i])`` returns alone: the rows are
        stacked into one batch for the same ``Embodiment.encode``/backbone/head/decode. A head that
        samples noise (flow, gr00t) draws ``randn(B, H, D)`` for the whole batch, which would make a
        row depend on its batch; so each row's noise is drawn here, in row order, with the single
        path's own call ``randn(1, H, D)`` from ``generators[i]`` (None: the global RNG) and handed
        over as ``noise``. With the global RNG the rows get the noise consecutive single calls would
        have got; with per-row generators a row's result does not depend on its batch at all."""
        n = len(raw_obs)
        if n != len(instructions) or (generators is not None and len(generators) != n):
            raise ValueError(f"predict_actions: {n} observations, {len(instructions)} instructions")
        if n == 0:
            return []
        keys = set(raw_obs[0])
        if any(set(o) != keys for o in raw_obs[1:]):
            raise ValueError("predict_actions: the observations do not all have the same keys")
        was_training = self.training
        if was_training:
            self.eval()
        obs = self.embodiment.encode_env_batch(raw_obs, instructions)
        if "noise" not in sample_kwargs and "noise" in inspect.signature(self.head.sample).parameters:
            h, d = int(self.head.horizon), int(self.head.action_dim)
            gens = generators if generators is not None else [None] * n
            sample_kwargs["noise"] = torch.cat(
                [torch.randn(1, h, d, generator=g, device=self.device) for g in gens]
            )
        chunk = self.predict_chunk(obs, **sample_kwargs)
        state_raw = {
            k.key: np.stack([np.asarray(o[k.key]) for o in raw_obs])
            for k in self.embodiment.state_keys()
            if k.key in keys
        }
        out = self.embodiment.decode(chunk, state_raw)
        if was_training:
            self.train()
        return [out[i] for i in range(n)]

    # -- policy directory ---------------------------------------------------------------------------
    def save_policy_dir(
        self, path: str | Path, state: dict[str, Tensor] | None = None, assets: dict[str, bytes] | None = None
    ) -> Path:
        """Write the policy directory atomically (temp sibling, fsync, manifest, rename).

        ``state``: the full weights when this module's own ``state_dict`` would be a shard (FSDP
        gathers them on every rank first; see ``plug_vla.training.train.full_state_for_policy``).
        ``assets``: the asset files' bytes as a checkpoint kept them (an export writes those, not a
        re-save of the tokenizers loaded from them)."""
        if self.meta is None:
            raise ValueError("policy has no PolicyMeta (build it with plug_vla.compose.build.build_policy)")
        state = state if state is not None else self.state_dict()
        state = {k: v.detach().cpu().contiguous() for k, v in state.items()}
        bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
        if bad:
            raise FloatingPointError(f"refusing to save a policy with non-finite weights: {bad[:5]}")
        path = Path(path)
        with atomic_dir(path) as tmp:
            save_file(state, str(tmp / WEIGHTS))
            cfg = {
                "format": "plug_vla.policy/1",
                "backbone": self.meta.backbone,
                "head": self.meta.head,
                "embodiment": self.meta.embodiment,
                "optim": {k: v for k, v in self.optim.__dict__.items()},
                "recipe": self.meta.recipe,
            }
            (tmp / "config.json").write_text(json.dumps(cfg, indent=1, default=str))
            (tmp / "stats.json").write_text(self.embodiment.stats_json())
            (tmp / "schema.json").write_text(json.dumps(self.embodiment.describe(), indent=1, default=str))
            (tmp / "assets" / "backbone").mkdir(parents=True)
            (tmp / "assets" / "head").mkdir(parents=True)
            if assets is None:
                self.backbone.save_assets(tmp / "assets" / "backbone")
                self.head.save_assets(tmp / "assets" / "head")
            for rel, data in (assets or {}).items():
                (tmp / "assets" / rel).parent.mkdir(parents=True, exist_ok=True)
                (tmp / "assets" / rel).write_bytes(data)
        return path

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Every training checkpoint carries the stats and assets (tokenizers) a policy directory
        adds to weights and configs, so any checkpoint loads, serves and exports as a policy
        (``plug_vla/compose/load.py``). Plain str/bytes: ``torch.load(weights_only=True)`` reads them."""
        if self.embodiment.stats is None:
            return
        import tempfile

        with tempfile.TemporaryDirectory(prefix="plug_vla_assets_") as tmp:
            root = Path(tmp)
            for part, obj in (("backbone", self.backbone), ("head", self.head)):
                (root / part).mkdir()
                obj.save_assets(root / part)
            assets = {
                f.relative_to(root).as_posix(): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()
            }
        checkpoint[CKPT_KEY] = {
            "format": "plug_vla.policy/1",
            "stats": self.embodiment.stats_json(),
            "assets": assets,
        }

    @classmethod
    def from_dir(cls, path: str | Path, map_location: str = "cpu", verify: bool = True) -> VLAPolicy:
        """Load a policy directory; the manifest is verified before any weight is read."""
        path = Path(path)
        if not (path / "config.json").exists():
            raise FileNotFoundError(f"{path} is not a policy directory (no config.json)")
        if verify:
            verify_manifest(path)
        cfg = json.loads((path / "config.json").read_text())
        stats = json.loads((path / "stats.json").read_text())
        backbone, head, embodiment = build_components(
            cfg["backbone"], cfg["head"], cfg["embodiment"], stats=stats, assets=path / "assets"
        )
        saved_schema = json.loads((path / "schema.json").read_text())
        now = json.loads(json.dumps(embodiment.describe(), default=str))
        if saved_schema != now:
            raise IntegrityError(
                f"{path}: schema.json does not match embodiment {cfg['embodiment'].get('name')!r} as built "
                "now (its declaration changed since the policy was saved)"
            )
        optim = OptimConfig(**{k: tuple(v) if k == "betas" else v for k, v in cfg.get("optim", {}).items()})
        meta = PolicyMeta(cfg["backbone"], cfg["head"], cfg["embodiment"], cfg.get("recipe", {}))
        policy = cls(backbone, head, embodiment, optim, meta)
        policy.load_weights(path, map_location)
        policy.eval()
        return policy

    def load_weights(self, path: str | Path, map_location: str = "cpu") -> None:
        """Load a policy directory's weights strictly (every key, every shape): ``from_dir`` and a
        fine-tune's ``init.policy`` share it. The caller verified the manifest."""
        path = Path(path)
        self.load_state_strict(load_file(str(path / WEIGHTS), device=map_location), str(path))

    def load_state_strict(self, state: dict[str, Tensor], where: str) -> None:
        """Every key and every shape, or an error naming the first differences and ``where``."""
        own = self.state_dict()
        shapes = [
            f"{k} {tuple(v.shape)} (model {tuple(own[k].shape)})"
            for k, v in state.items()
            if k in own and own[k].shape != v.shape
        ]
        missing = [k for k in own if k not in state]
        unexpected = [k for k in state if k not in own]
        if missing or unexpected or shapes:
            raise IntegrityError(
                f"{where}: weights do not match the model: missing {missing[:5]}, unexpected "
                f"{unexpected[:5]}, other shapes {shapes[:5]}"
            )
        self.load_state_dict(state, strict=True)

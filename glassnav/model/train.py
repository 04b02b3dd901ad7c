"""``glassnav train DATA_ROOT``: train a GlassFormer (or the RGB-only SegFormer baseline) on a dataset
in the reference layout.

AdamW, linear warm-up then polynomial decay, loss BCE + Lovasz hinge (the paper), validation IoU
(dataset-level, as the reference) after every ``val_every`` epochs. The out folder gets:

```
OUT/config.json          the TrainConfig used, plus what the run found (device, world size, data)
OUT/log.csv              epoch, step, loss, val_iou, lr, seconds (one row per epoch)
OUT/best.safetensors     the weights with the best validation IoU, and best.json, their model card
OUT/last.pt              model / optimizer / scheduler / epoch / step, for --resume (tensors and
                         primitives only, so torch.load(weights_only=True) reads it)
```
Under ``torchrun --nproc_per_node N`` (RANK / WORLD_SIZE / LOCAL_RANK set) it trains with
DistributedDataParallel (gloo on CPU, nccl with CUDA); each rank sees its own shard, only rank 0 writes.
Also runnable as ``python -m glassnav.model.train DATA_ROOT ...`` with the CLI's arguments.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler, Sampler

from glassnav.config import _integers, non_negative_int, parse_size, read_mapping_file
from glassnav.errors import CheckpointError, ConfigError, GlassnavError, InputError
from glassnav.exports import atomic_write
from glassnav.inputs import is_finite_number
from glassnav.model.data import AugmentConfig, SegDataset, manifest_summary
from glassnav.model.losses import BCELovaszLoss
from glassnav.model.seg_metrics import SegMetrics

log = logging.getLogger("glassnav.train")

LOG_COLUMNS = ("epoch", "step", "loss", "val_iou", "lr", "seconds")


@dataclass
class TrainConfig:
    """Training settings; every field is written to OUT/config.json and into the model card."""

    data_root: str = ""
    model: str = "glassformer_b0_fast"
    out: str = ""                      # "" -> runs/<model>
    epochs: int = 40
    batch_size: int = 8                # per process
    lr: float = 1e-3                   # from scratch; 6e-5 is SegFormer's for a pretrained encoder
    weight_decay: float = 0.01         # not on biases, norms and the RadarAttention gamma (1-D / 0-D)
    warmup_iters: int = 200
    poly_power: float = 1.0
    size_hw: tuple[int, int] | None = None   # None -> the model card's input_size
    num_workers: int = 2
    seed: int = 0
    val_every: int = 1                 # epochs; the last epoch is always validated
    resume: bool = False               # continue from OUT/last.pt when it is there
    max_steps: int | None = None       # stop after this many optimizer steps in all (smoke tests)
    threads: int = 0                   # CPU threads per process; 0 -> cores / local processes
    device: str = "auto"               # auto | cpu | cuda
    augment: bool = True
    train_lighting: tuple[str, ...] | None = None   # keep only these lightings for training
    bce_weight: float = 1.0
    lovasz_weight: float = 1.0
    grad_clip: float = 0.0             # max gradient norm; 0 -> off
    radar_drop_p: float = 0.0          # chance of an empty radar prior per training sample (AugmentConfig)
    init: str | None = None            # start from these weights (any checkpoint load_model reads)
    progress: bool = True

    def validate(self) -> "TrainConfig":
        self._check_types()
        if not self.data_root:
            raise ConfigError("train.data_root: a dataset folder is required")
        if self.epochs < 1 or self.batch_size < 1 or self.val_every < 1:
            raise ConfigError("train.epochs, batch_size and val_every must be >= 1")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.warmup_iters >= 0 and self.poly_power > 0):
            raise ConfigError("train.lr and poly_power must be > 0, weight_decay and warmup_iters >= 0")
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError("train.max_steps must be >= 1 (or null for no limit)")
        if self.size_hw is not None and (len(self.size_hw) != 2 or min(self.size_hw) < 32):
            raise ConfigError(f"train.size_hw: expected [H, W] of at least 32 px, got {self.size_hw}")
        if not 0.0 <= self.radar_drop_p <= 1.0:
            raise ConfigError(f"train.radar_drop_p must be in [0, 1], got {self.radar_drop_p}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"train.device: expected auto, cpu or cuda, got {self.device!r}")
        if self.num_workers < 0 or self.threads < 0 or self.grad_clip < 0 or min(self.bce_weight, self.lovasz_weight) < 0:
            raise ConfigError("train.num_workers, threads, grad_clip, bce_weight and lovasz_weight must be >= 0")
        return self

    def _check_types(self) -> None:
        """ConfigError naming the field whose value is of the wrong kind (a config file's "3" for 3)."""
        def fail(name: str, expected: str) -> None:
            raise ConfigError(f"train.{name}: expected {expected}, got {getattr(self, name)!r}")

        _integers(self, "epochs", "batch_size", "warmup_iters", "num_workers", "seed", "val_every", "threads",
                  *(("max_steps",) if self.max_steps is not None else ()))
        for name in ("lr", "weight_decay", "poly_power", "bce_weight", "lovasz_weight", "grad_clip", "radar_drop_p"):
            if not is_finite_number(getattr(self, name)):
                fail(name, "a finite number")
        for name in ("resume", "augment", "progress"):
            if not isinstance(getattr(self, name), bool):
                fail(name, "true or false")
        for name in ("data_root", "model", "out", "device"):
            if not isinstance(getattr(self, name), str):
                fail(name, "a string")
        if self.init is not None and not isinstance(self.init, str):
            fail("init", "a weights file path or null")
        if self.size_hw is not None and not (isinstance(self.size_hw, (tuple, list)) and len(self.size_hw) == 2
                                             and all(isinstance(v, int) and not isinstance(v, bool)
                                                     for v in self.size_hw)):
            fail("size_hw", "[H, W], two integers, or null")
        if self.train_lighting is not None and not (isinstance(self.train_lighting, (tuple, list))
                                                    and all(isinstance(v, str) for v in self.train_lighting)):
            fail("train_lighting", "a list of lighting names or null")

    def out_dir(self) -> Path:
        return Path(self.out or f"runs/{self.model}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for key in ("size_hw", "train_lighting"):
            d[key] = list(d[key]) if d[key] is not None else None
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"train: unknown field(s) {unknown}; known: {sorted(names)}")
        data = dict(data)
        for key in ("size_hw", "train_lighting"):
            if isinstance(data.get(key), list):  # a string stays a string, and validate names it
                data[key] = tuple(data[key])
        return cls(**data).validate()


# --- schedule, step, validation (no I/O) -------------------------------------------------------------

def lr_factor(step: int, warmup_iters: int, total_steps: int, power: float) -> float:
    """Multiplier of the base lr at optimizer step ``step`` (0-based): a linear warm-up
    (step + 1) / warmup_iters, capped by the polynomial decay (1 - step / total_steps) ** power."""
    warm = (step + 1) / warmup_iters if warmup_iters > 0 else 1.0
    poly = max(0.0, 1.0 - step / max(1, total_steps)) ** power
    return min(1.0, warm, poly)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Weight decay on matrices and kernels only; biases, norm scales and gamma (ndim <= 1) get none."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.ndim > 1 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def train_step(model: nn.Module, batch: dict[str, torch.Tensor], optimizer: torch.optim.Optimizer,
               criterion: nn.Module, device: torch.device, grad_clip: float = 0.0) -> float:
    """One optimizer step on ``batch`` (SegDataset items, collated); returns the loss before the step."""
    rgb = batch["rgb"].to(device, non_blocking=True)
    radar = batch["radar_mask"].to(device, non_blocking=True)
    gt = batch["gt"].to(device, non_blocking=True)
    loss = criterion(model(rgb, radar), gt)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip > 0:
        nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return float(loss.detach())


@torch.no_grad()
def validate(model: nn.Module, loader: DataLoader, device: torch.device) -> SegMetrics:
    """Metrics of ``model`` over ``loader`` at the loader's size (this process's shard only)."""
    was_training = model.training
    model.eval()
    metrics = SegMetrics()
    for batch in loader:
        logits = model(batch["rgb"].to(device), batch["radar_mask"].to(device))
        metrics.update(torch.sigmoid(logits.float()), batch["gt"])
    model.train(was_training)
    return metrics


class _ShardSampler(Sampler[int]):
    """Every ``world``-th index from ``rank``: a disjoint split without DistributedSampler's padding,
    so distributed validation counts each frame exactly once."""

    def __init__(self, n: int, rank: int, world: int):
        self.indices = list(range(rank, n, world))

    def __iter__(self):
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


# --- the application ---------------------------------------------------------------------------------

@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    backend: str | None = None

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_dist(config: TrainConfig) -> tuple[_Dist, torch.device]:
    env = os.environ
    d = _Dist(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0)),
              int(env.get("LOCAL_WORLD_SIZE", env.get("WORLD_SIZE", 1))))
    use_cuda = config.device == "cuda" or (config.device == "auto" and torch.cuda.is_available())
    if use_cuda and not torch.cuda.is_available():
        raise ConfigError("train.device: cuda asked for but torch sees no CUDA device")
    if use_cuda:
        torch.cuda.set_device(d.local_rank)
        device = torch.device("cuda", d.local_rank)
    else:
        device = torch.device("cpu")
        torch.set_num_threads(config.threads or max(1, (os.cpu_count() or 1) // d.local_world))
    if d.world > 1 and not dist.is_initialized():
        d.backend = "nccl" if use_cuda else "gloo"
        dist.init_process_group(backend=d.backend)
    elif dist.is_initialized():
        d.backend = dist.get_backend()
    return d, device


def _all_reduce(t: torch.Tensor, d: _Dist, device: torch.device) -> torch.Tensor:
    if d.world == 1:
        return t
    moved = t.to(device)
    dist.all_reduce(moved)
    return moved.cpu()


def _loader(ds: SegDataset, config: TrainConfig, sampler: Sampler, epoch: int, rank: int,
            drop_last: bool, device: torch.device) -> DataLoader:
    # the generator seeds the workers' torch RNG (augmentation) reproducibly per epoch and rank
    g = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch * 1009 + rank)
    return DataLoader(ds, batch_size=config.batch_size, sampler=sampler, num_workers=config.num_workers,
                      drop_last=drop_last, generator=g, pin_memory=device.type == "cuda",
                      persistent_workers=False)


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    tmp.replace(path)


def _card(model: nn.Module, config: TrainConfig, size_hw: tuple[int, int], info: dict[str, Any]) -> dict[str, Any]:
    card = dict(getattr(model, "default_card", {}) or {})
    card["input_size"] = [int(size_hw[0]), int(size_hw[1])]
    card["training"] = info | {"config": config.to_dict()}
    return card


def init_weights(model: nn.Module, path: str | os.PathLike) -> list[str]:
    """Load the weights at ``path`` (any file ``load_model`` reads) into ``model``; returns the modules
    left at their fresh initialisation. A GlassFormer may start from an RGB-only SegFormer with the same encoder
    and decoder: RadarAttention, which that model lacks, stays fresh (its learnt scale gamma starts at
    0.1, so the network starts close to the RGB-only one). Encoder-only files (ImageNet MiT weights in
    any naming load_model reads) fill the encoder of any variant, everything else fresh. A
    ``segformer_hf_*`` takes a many-label transformers SegFormer (an ADE20k model) whole but its
    classifier, as the original builds its baseline. Anything else must match key for key."""
    from glassnav.model import load_model
    from glassnav.model.checkpoint import load_state_dict_strict, read_state_dict
    from glassnav.model.keys import (detect_scheme, encoder_state_dict, has_hf_decode_head, hf_segmentation_state_dict,
                                     is_hf_segmentation)
    from glassnav.model.segformer_hf import SegFormerHF

    raw = read_state_dict(path)
    if isinstance(model, SegFormerHF) and has_hf_decode_head(raw) and not is_hf_segmentation(raw):
        # a many-label SegFormer (ADE20k, say): all but its classifier, as the original re-heads it
        state = {k: v for k, v in hf_segmentation_state_dict(raw).items() if not k.startswith("decode_head.classifier.")}
        own = model.state_dict()
        load_state_dict_strict(model, {**own, **state}, source=str(path))
        return sorted({".".join(k.split(".")[:2]) for k in own if k not in state})
    whole = detect_scheme(raw)[0] == "glassformer" or (is_hf_segmentation(raw) and isinstance(model, SegFormerHF))
    if not whole:
        mit, scheme, _ = encoder_state_dict(raw)
        load_state_dict_strict(model.encoder, mit, f"{path} ({scheme} encoder)", key_prefix="encoder.")
        encoder = next(f"{name}." for name, child in model.named_children() if child is model.encoder)
        return sorted({k.split(".")[0] if not k.startswith(("radar_attn.", "decode_head.")) else ".".join(k.split(".")[:2])
                       for k in model.state_dict() if not k.startswith(encoder)})
    state = load_model(path).state_dict()
    own = model.state_dict()
    fresh = [k for k in own if k not in state]
    if fresh and all(k.startswith("radar_attn.") for k in fresh):
        state = {**own, **state}
    load_state_dict_strict(model, state, source=str(path))
    return sorted({".".join(k.split(".")[:2]) for k in fresh})


def train(config: TrainConfig) -> dict[str, Any]:
    """Train as ``config`` says; returns ``{"best_val_iou", "best_epoch", "best_val", "epochs", "steps",
    "final_loss", "history", "out", "world_size"}`` (the same on every rank)."""
    from tqdm import tqdm

    from glassnav.model import create_model, save_model

    config = config.validate()
    out = config.out_dir()
    held = [name for name in ("best.safetensors", "last.pt") if (out / name).is_file()]
    if held and not config.resume:
        raise ConfigError(f"--out {out}: holds a training run ({', '.join(held)}); continue it with --resume or "
                          f"choose another --out (a run is never overwritten)")
    if held and "last.pt" not in held:
        raise ConfigError(f"--out {out}: holds best.safetensors but no last.pt to resume from; choose another --out "
                          f"(a run is never overwritten)")
    d, device = _setup_dist(config)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(config.seed)  # same initial weights on every rank (DDP also broadcasts rank 0's)
    model = create_model(config.model)
    init_fresh = init_weights(model, config.init) if config.init else None
    card = dict(getattr(model, "default_card", {}) or {})
    size_hw = tuple(config.size_hw or card.get("input_size") or (192, 256))
    model.to(device)

    root = Path(config.data_root)
    train_ds = SegDataset(root, "train", size_hw, config.augment, card, lighting=config.train_lighting,
                          augment_config=AugmentConfig(radar_drop_p=config.radar_drop_p))
    val_ds = SegDataset(root, "val", size_hw, False, card) if (root / "val" / "images").is_dir() else None
    if len(train_ds) == 0:
        raise InputError(f"{root}: no training frames in train/ (images + radar_mask + gt_masks)")
    if val_ds is not None and len(val_ds) == 0:
        val_ds = None
    drop_last = len(train_ds) >= config.batch_size * d.world
    per_rank = len(train_ds) // d.world if drop_last else math.ceil(len(train_ds) / d.world)
    steps_per_epoch = max(1, per_rank // config.batch_size if drop_last else math.ceil(per_rank / config.batch_size))
    total_steps = config.epochs * steps_per_epoch
    if config.max_steps is not None:
        total_steps = min(total_steps, config.max_steps)

    optimizer = torch.optim.AdamW(param_groups(model, config.weight_decay), lr=config.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, config.warmup_iters, total_steps, config.poly_power))
    criterion = BCELovaszLoss(config.bce_weight, config.lovasz_weight)

    start_epoch, step, best_iou, best_epoch, best_val = 0, 0, -1.0, 0, None
    last_path = out / "last.pt"
    resumed = False
    if config.resume and last_path.is_file():
        state = _load_last(last_path, model, optimizer, scheduler)
        start_epoch, step = int(state["epoch"]), int(state["step"])
        best_iou, best_epoch, best_val = float(state["best_val_iou"]), int(state["best_epoch"]), state["best_val"]
        if d.world == 1:
            torch.set_rng_state(state["torch_rng"])  # the same augmentation stream as an unbroken run
        else:
            torch.manual_seed(config.seed + d.rank + 7919 * step)  # saved state is rank 0's only
        resumed = True
    elif config.resume and d.main:
        log.info("%s: no last.pt, starting from scratch", out)
    if not resumed:
        torch.manual_seed(config.seed + d.rank)  # augmentation in the main process differs by rank

    train_model: nn.Module = model
    if d.world > 1:
        train_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[d.local_rank] if device.type == "cuda" else None)

    info = {"world_size": d.world, "backend": d.backend, "device": str(device), "threads": torch.get_num_threads(),
            "torch": torch.__version__, "size_hw": list(size_hw), "train_frames": len(train_ds),
            "val_frames": len(val_ds) if val_ds is not None else 0, "steps_per_epoch": steps_per_epoch,
            "total_steps": total_steps, "loss": "bce_with_logits + lovasz_hinge (per image)",
            "augment": dataclasses.asdict(train_ds.augment_config) if config.augment else None,
            "data": manifest_summary(root) if d.main else None, "resumed_from_step": step if resumed else None,
            "init_fresh": init_fresh}
    if d.main:
        _write_json(out / "config.json", {"train": config.to_dict(), "run": info})
        if not resumed or not (out / "log.csv").is_file():
            with open(out / "log.csv", "w", newline="") as f:
                csv.writer(f).writerow(LOG_COLUMNS)

    history: list[dict[str, Any]] = []
    samples_first_epoch: list[list[int]] | None = None
    epoch = start_epoch
    last_loss = float("nan")
    while epoch < config.epochs and step < total_steps:
        t0 = time.perf_counter()
        if d.world > 1:
            sampler: Sampler = DistributedSampler(train_ds, d.world, d.rank, shuffle=True, seed=config.seed,
                                                  drop_last=drop_last)
            sampler.set_epoch(epoch)
        else:
            sampler = RandomSampler(train_ds, generator=torch.Generator().manual_seed(config.seed + epoch))
        loader = _loader(train_ds, config, sampler, epoch, d.rank, drop_last, device)
        n_left = min(steps_per_epoch, total_steps - step)
        bar = tqdm(total=n_left, desc=f"epoch {epoch + 1}/{config.epochs}", unit="step",
                   disable=not (d.main and config.progress), leave=False)
        sums = torch.zeros(2, dtype=torch.float64)  # loss sum, steps
        seen: list[int] = []
        train_model.train()
        for batch in loader:
            if sums[1] >= n_left:
                break
            loss = train_step(train_model, batch, optimizer, criterion, device, config.grad_clip)
            scheduler.step()
            step += 1
            sums += torch.tensor([loss, 1.0], dtype=torch.float64)
            seen.extend(int(i) for i in batch["index"])
            bar.set_postfix(loss=f"{loss:.4f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
            bar.update(1)
        bar.close()
        sums = _all_reduce(sums, d, device)
        last_loss = float(sums[0] / max(1.0, float(sums[1])))
        if samples_first_epoch is None:
            samples_first_epoch = _gather_lists(seen, d)
        epoch += 1

        finished = epoch >= config.epochs or step >= total_steps
        val_metrics = None
        if val_ds is not None and (epoch % config.val_every == 0 or finished):
            shard = _ShardSampler(len(val_ds), d.rank, d.world)
            val_loader = DataLoader(val_ds, batch_size=config.batch_size, sampler=shard,
                                    num_workers=config.num_workers)
            _broadcast_buffers(model, d)
            metrics = validate(model, val_loader, device)
            merged = SegMetrics()
            merged.add_state(_all_reduce(metrics.state(), d, device))
            val_metrics = merged.compute()
        improved = val_metrics is not None and val_metrics["iou"] > best_iou
        if improved:
            best_iou, best_epoch, best_val = val_metrics["iou"], epoch, _floats(val_metrics)
        row = {"epoch": epoch, "step": step, "loss": round(last_loss, 6),
               "val_iou": round(val_metrics["iou"], 6) if val_metrics else "",
               "lr": f"{scheduler.get_last_lr()[0]:.6g}", "seconds": round(time.perf_counter() - t0, 3)}
        history.append(row)
        if d.main:
            if improved or val_ds is None:
                if val_ds is None:
                    best_epoch = epoch
                train_info = {k: v for k, v in info.items() if k != "augment"} | {
                    "epochs": epoch, "steps": step, "best_epoch": best_epoch, "best_val": best_val}
                save_model(model, out / "best.safetensors", _card(model, config, size_hw, train_info))
            with open(out / "log.csv", "a", newline="") as f:
                csv.writer(f).writerow([row[c] for c in LOG_COLUMNS])
            state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                     "scheduler": scheduler.state_dict(), "epoch": epoch, "step": step,
                     "best_val_iou": best_iou, "best_epoch": best_epoch, "best_val": best_val,
                     "torch_rng": torch.get_rng_state(), "config": config.to_dict()}
            # whole or not at all: a kill while saving keeps the previous epoch's last.pt to resume from
            atomic_write(last_path, lambda f: torch.save(state, f))
            log.info("epoch %d step %d loss %.4f val IoU %s", epoch, step, last_loss, row["val_iou"])

    info["samples_first_epoch"] = samples_first_epoch
    info["final_step"] = step
    if d.main:
        _write_json(out / "config.json", {"train": config.to_dict(), "run": info})
    if d.world > 1:
        dist.barrier()
    return {"best_val_iou": best_iou if best_iou >= 0 else None, "best_epoch": best_epoch, "best_val": best_val,
            "epochs": epoch, "steps": step, "final_loss": last_loss, "history": history, "out": str(out),
            "world_size": d.world}


def _load_last(path: Path, model: nn.Module, optimizer, scheduler) -> dict[str, Any]:
    """Restore a run from its ``last.pt`` (CheckpointError naming the file when it cannot be)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a torn or foreign file: torch raises RuntimeError, UnpicklingError, ...
        raise CheckpointError(f"{path}: not a readable training checkpoint ({type(exc).__name__}: {exc}); "
                              f"train into another --out") from None
    keys = ("model", "optimizer", "scheduler", "epoch", "step", "best_val_iou", "best_epoch", "best_val", "torch_rng")
    missing = [k for k in keys if not isinstance(state, dict) or k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a glassnav training checkpoint (no {', '.join(missing)})")
    try:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
    except (RuntimeError, ValueError, KeyError) as exc:
        saved = state.get("config", {}).get("model") if isinstance(state.get("config"), dict) else None
        raise CheckpointError(f"{path}: saved by a run of another model ({saved!r}) or settings, so "
                              f"--resume cannot continue it with {type(model).__name__}: {exc}") from None
    return state


def _broadcast_buffers(model: nn.Module, d: _Dist) -> None:
    """Rank 0's buffers (BatchNorm statistics) on every rank. DDP copies them at the start of each
    forward pass, so after the last step each rank holds the statistics of its own last batch; the
    model validated must be the one rank 0 saves."""
    if d.world > 1:
        for buffer in model.buffers():
            dist.broadcast(buffer.data, src=0)


def _floats(metrics: dict[str, Any]) -> dict[str, float | int]:
    return {k: (float(v) if isinstance(v, float) else int(v)) for k, v in metrics.items()}


def _gather_lists(values: list[int], d: _Dist) -> list[list[int]]:
    """This epoch's sample indices of every rank (rank order), for the record in config.json."""
    if d.world == 1:
        return [values]
    gathered: list[Any] = [None] * d.world
    dist.all_gather_object(gathered, values)
    return gathered


# --- command line ------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``glassnav train`` (and ``python -m glassnav.model.train``)."""
    p = parser
    p.add_argument("data_root", help="dataset folder: {train,val,test}/{images,radar_mask,gt_masks}")
    p.add_argument("--model", default=None, help="model name (default: glassformer_b0_fast)")
    p.add_argument("--out", default=None, help="output folder (default: runs/<model>)")
    p.add_argument("--config", default=None, help="JSON or YAML file with TrainConfig fields")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="per process")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--weight-decay", type=float, default=None)
    p.add_argument("--warmup-iters", type=int, default=None)
    p.add_argument("--poly-power", type=float, default=None)
    p.add_argument("--size", default=None, help="input size WxH, e.g. 256x192 (default: the model card's)")
    p.add_argument("--num-workers", type=non_negative_int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--val-every", type=int, default=None, help="validate every N epochs")
    p.add_argument("--resume", action="store_true", default=None, help="continue from OUT/last.pt")
    p.add_argument("--max-steps", type=int, default=None, help="stop after N optimizer steps in all")
    p.add_argument("--threads", type=non_negative_int, default=None, help="CPU threads per process (0: auto)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None)
    p.add_argument("--no-augment", dest="augment", action="store_false", default=None)
    p.add_argument("--train-lighting", default=None, help="comma list, e.g. dim,dark")
    p.add_argument("--grad-clip", type=float, default=None)
    p.add_argument("--radar-drop", dest="radar_drop_p", type=float, default=None,
                   help="chance of an empty radar prior per training sample (default 0)")
    p.add_argument("--init", default=None, help="start from these weights (a GlassFormer may start from RGB-only SegFormer weights: RadarAttention stays fresh)")
    p.add_argument("--no-progress", dest="progress", action="store_false", default=None)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Defaults < --config file < explicit flags."""
    data: dict[str, Any] = {}
    if args.config:
        data = _read_config_file(Path(args.config))
    data["data_root"] = args.data_root
    for name in ("model", "out", "epochs", "batch_size", "lr", "weight_decay", "warmup_iters", "poly_power",
                 "num_workers", "seed", "val_every", "resume", "max_steps", "threads", "device", "augment",
                 "grad_clip", "init", "progress", "radar_drop_p"):
        value = getattr(args, name, None)
        if value is not None:
            data[name] = value
    if args.size:
        w, h = parse_size(args.size)
        data["size_hw"] = (h, w)
    if args.train_lighting:
        data["train_lighting"] = tuple(s.strip() for s in args.train_lighting.split(",") if s.strip())
    return TrainConfig.from_dict(data)


def _read_config_file(path: Path) -> dict[str, Any]:
    data = read_mapping_file(path)
    if "train" in data and isinstance(data["train"], dict):
        data = data["train"]  # an OUT/config.json of an earlier run
    return data


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    result = train(config)
    if int(os.environ.get("RANK", 0)) == 0:
        best = result["best_val_iou"]
        print(f"trained {result['steps']} steps / {result['epochs']} epochs; best val IoU "
              f"{'n/a' if best is None else f'{best:.4f}'} (epoch {result['best_epoch']}); "
              f"wrote {result['out']}/best.safetensors")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m glassnav.model.train", description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="glassnav: %(message)s")
    try:
        return run(args)
    except GlassnavError as exc:
        print(f"glassnav: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


if __name__ == "__main__":
    sys.exit(main())

"""Training loop: unsupervised NccFlow training on one CPU/GPU or many GPUs (DistributedDataParallel).

* Deterministic and exactly resumable: the batch of step ``s`` (indices and augmentation seeds) is a pure
  function of (seed, s, rank), and checkpoints hold the model, optimiser, schedule, step, RNG states and the
  resolved configuration, so ``resume`` continues the same loss curve.
* Checkpoints are written atomically (temporary file + rename); the last ``keep_last`` and the best by
  validation EPE are kept; only rank 0 writes checkpoints and logs.
* A non-finite loss stops the run naming the non-finite terms and the last good checkpoint; Ctrl-C saves a
  checkpoint of the last completed step and exits cleanly.
* Launch several processes with ``torchrun --nproc_per_node N -m nccflow train ...`` (NCCL on GPUs, gloo on
  CPUs).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm import tqdm

from .augment import PhotometricAugmentation, random_geometric
from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import TrainConfig, config_from_dict
from .data import from_spec
from .estimator import Estimator
from .evaluate import evaluate
from .losses import UnsupervisedObjective
from .models import build_model

__all__ = ["train", "TrainingError", "TrainResult", "find_latest_checkpoint"]

log = logging.getLogger("nccflow.train")


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, incompatible resume); the message says what and where."""


@dataclass
class TrainResult:
    step: int
    out_dir: Path
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    best_epe: float
    history: list[dict]
    interrupted: bool = False


class _StepBatches(Sampler):
    """Yields, for every step from ``start``, the batch of (dataset index, augmentation seed) of one rank:
    a pure function of (seed, step, rank), which makes resuming exact without saving sampler state."""

    def __init__(self, length: int, batch: int, seed: int, start: int, stop: int, rank: int) -> None:
        self.length, self.batch, self.seed = length, batch, seed
        self.start, self.stop, self.rank = start, stop, rank

    def __iter__(self):
        for step in range(self.start, self.stop):
            rng = np.random.default_rng([self.seed, step, self.rank])
            idx = rng.integers(0, self.length, size=self.batch)
            seeds = rng.integers(0, 2**31, size=self.batch)
            yield [(int(i), int(s)) for i, s in zip(idx, seeds)]

    def __len__(self) -> int:
        return self.stop - self.start


class _Augmented(Dataset):
    """Training view of a dataset: geometric augmentation seeded per sample by the batch sampler."""

    def __init__(self, dataset: Dataset, config: TrainConfig) -> None:
        self.dataset, self.config = dataset, config

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        index, seed = item
        sample = self.dataset[index]
        sample = random_geometric(sample, self.config.augment.geometric, np.random.default_rng(seed))
        return {"images": sample["images"]}


def _lr_factor(config: TrainConfig):
    opt = config.optim

    def factor(step: int) -> float:
        f = 1.0
        if opt.warmup_steps > 0 and step < opt.warmup_steps:
            f = (step + 1) / opt.warmup_steps
        if opt.schedule == "exponential":
            f *= 0.5 ** (step / max(opt.decay_every, 1))
        elif opt.schedule != "constant":
            raise TrainingError(f"optim.schedule must be 'constant' or 'exponential', got {opt.schedule!r}")
        return max(f, opt.min_lr / opt.lr)

    return factor


def _frames_only(dataset) -> None:
    """Unsupervised training reads only the frames: spare synthetic parts the cost of their ground truth."""
    from torch.utils.data import ConcatDataset

    from .data import SyntheticFlow

    for part in dataset.datasets if isinstance(dataset, ConcatDataset) else [dataset]:
        if isinstance(part, SyntheticFlow):
            part.ground_truth = "none"


def find_latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """The checkpoint of the highest step in ``out_dir/checkpoints`` (None if there is none)."""
    folder = Path(out_dir) / "checkpoints"
    steps = sorted(folder.glob("step_*.pt"))
    return steps[-1] if steps else None


def _setup_distributed(config: TrainConfig):
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        if config.device == "auto":
            device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        else:
            device = torch.device(config.device)
        return 0, 1, device
    use_cuda = torch.cuda.is_available() and config.device in ("auto", "cuda")
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    rank, local = dist.get_rank(), int(os.environ.get("LOCAL_RANK", "0"))
    if use_cuda:
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    return rank, dist.get_world_size(), device


def _rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def train(config: TrainConfig, resume: bool | str | os.PathLike = False, progress: bool = True,
          max_steps_this_run: int | None = None) -> TrainResult:
    """Run (or resume) training as configured; returns a :class:`TrainResult`.

    Args:
        config: the resolved configuration (see :mod:`nccflow.config`).
        resume: False, True (the latest checkpoint in ``config.out_dir``) or a checkpoint path.
        progress: show a progress bar (rank 0 only).
        max_steps_this_run: stop after this many steps of this call (the schedule still follows
            ``optim.steps``), saving a checkpoint; used to test resumption.
    """
    rank, world, device = _setup_distributed(config)
    is_main = rank == 0
    out = Path(config.out_dir)
    ckpt_dir = out / "checkpoints"
    if is_main:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    start_step, state = 0, None
    if resume:
        path = find_latest_checkpoint(out) if resume is True else Path(resume)
        if path is None:
            raise TrainingError(f"--resume: no checkpoint in {ckpt_dir} to resume from")
        state = load_checkpoint(path, map_location="cpu")
        if "optimizer" not in state or "step" not in state:
            raise CheckpointError(f"{path}: a model-only checkpoint cannot be resumed (no optimiser state)")
        saved = config_from_dict(state["config"])
        saved.out_dir = config.out_dir
        requested, stored = config.to_dict(), saved.to_dict()
        ignored = [k for k in requested if k not in ("out_dir", "optim") and requested[k] != stored[k]]
        ignored += [f"optim.{k}" for k, v in requested["optim"].items() if k != "steps" and v != stored["optim"][k]]
        if ignored and is_main:
            log.warning("resume: continuing with the configuration stored in %s; requested changes to %s are "
                        "ignored (only optim.steps may change on resume)", path, ", ".join(ignored))
        if saved.optim.steps != config.optim.steps and is_main:
            log.info("resume: training length changed from %d to %d steps", saved.optim.steps, config.optim.steps)
        saved.optim.steps = config.optim.steps
        config = saved
        start_step = int(state["step"])
        log.info("resuming from %s at step %d", path, start_step)

    if config.selfsup_start_fraction is not None and config.selfsup_start_fraction >= 0:
        config.loss.selfsup_start_step = int(round(config.selfsup_start_fraction * config.optim.steps))

    torch.manual_seed(config.seed + rank)
    model = build_model(config.model.name, **config.model.options).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.optim.lr, betas=tuple(config.optim.betas))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_factor(config))
    if state is None and config.init_from:
        init = load_checkpoint(config.init_from)
        if init["model"]["name"] != config.model.name:
            raise TrainingError(f"init_from {config.init_from}: holds a {init['model']['name']!r} network, the run "
                                f"trains {config.model.name!r}")
        try:
            model.load_state_dict(init["state_dict"])
        except RuntimeError as e:
            raise TrainingError(f"init_from {config.init_from}: weights do not fit the configured network ({e})") from e
        log.info("initialised the network from %s", config.init_from)
    if state is not None:
        model.load_state_dict(state["state_dict"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        rng = state.get("rng", {}).get(str(rank)) or state.get("rng", {}).get("0")
        if rng:
            _set_rng_state(rng, device)
    net = model
    if world > 1:
        ids = [device.index] if device.type == "cuda" else None
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)

    if is_main:
        log.info("device: %s%s; world size %d; batch %d per process, effective batch %d; learning rate %g",
                 device, f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else " (no CUDA)",
                 world, config.optim.batch_size, config.optim.batch_size * world, config.optim.lr)
        log.info("resolved configuration:\n%s", json.dumps(config.to_dict(), indent=2))
        if config.data.val and config.data.val.strip() == config.data.train.strip():
            log.warning("the validation set is the training set (%s): validation EPE is not a held-out measure",
                        config.data.val)

    synthetic = dict(config.data.synthetic)
    if "size" in synthetic:
        synthetic["size"] = tuple(synthetic["size"])
    train_set = from_spec(config.data.train, **synthetic)
    _frames_only(train_set)
    val_set = from_spec(config.data.val, **synthetic) if config.data.val else None
    stop = config.optim.steps
    if max_steps_this_run is not None:
        stop = min(stop, start_step + max_steps_this_run)
    loader = DataLoader(_Augmented(train_set, config),
                        batch_sampler=_StepBatches(len(train_set), config.optim.batch_size, config.seed, start_step,
                                                   stop, rank),
                        num_workers=config.data.workers, persistent_workers=False,
                        pin_memory=device.type == "cuda")
    objective = UnsupervisedObjective(config.loss)
    photometric = PhotometricAugmentation(config.augment.photometric_options) if config.augment.photometric else None

    metrics_file = out / "metrics.jsonl"
    if is_main and state is not None and metrics_file.exists():
        # Records past the resumed step belong to the interrupted run's lost tail: drop them so the file holds
        # one record per step, as an uninterrupted run would.
        kept = [line for line in metrics_file.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= start_step]
        metrics_file.write_text("".join(k + "\n" for k in kept))
    writer = None
    if is_main and config.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tensorboard"))
        except ImportError:
            writer = None
    history: list[dict] = []
    best_epe = state.get("best_epe", math.inf) if state is not None else math.inf
    best_path = ckpt_dir / "best.pt"
    last_path = find_latest_checkpoint(out) if is_main else None
    step = start_step
    collapse = 0
    interrupted = False

    def save(current_step: int) -> Path | None:
        nonlocal last_path
        if not is_main:
            return None
        rng = {str(rank): _rng_state(device)}
        path = save_checkpoint(ckpt_dir / f"step_{current_step:08d}.pt", config.model.name, config.model.options,
                               model.state_dict(), optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                               step=current_step, rng=rng, config=config.to_dict(), best_epe=best_epe)
        for old in sorted(ckpt_dir.glob("step_*.pt"))[:-max(config.keep_last, 1)]:
            old.unlink()
        last_path = path
        return path

    def validate(current_step: int) -> dict | None:
        nonlocal best_epe
        if val_set is None:
            return None
        model.eval()
        result = evaluate(Estimator(model, device=device), val_set, max_samples=config.data.val_max_samples,
                          progress=False)
        model.train()
        epe = result["image"]["epe"]
        record = {"step": current_step, "val_epe": epe, "val_flall": result["image"]["flall"]}
        if writer is not None:  # a panel of the first validation pair: image | flow | ground truth | error
            from .viz import make_panel

            sample = val_set[0]
            with torch.no_grad():
                flow = Estimator(model, device=device).predict_batch(sample["images"][0:1], sample["images"][1:2])[0]
            model.train()
            panel = make_panel(sample["images"][0].permute(1, 2, 0).numpy(), flow.permute(1, 2, 0).cpu().numpy(),
                               sample["flow"].permute(1, 2, 0).numpy(), sample["valid"].numpy())
            writer.add_image("val/panel", panel, current_step, dataformats="HWC")
        if epe < best_epe:
            best_epe = epe
            save_checkpoint(best_path, config.model.name, config.model.options, model.state_dict(),
                            step=current_step, config=config.to_dict(), best_epe=epe)
        return record

    bar = tqdm(total=stop, initial=start_step, disable=not (progress and is_main), desc="train", dynamic_ncols=True)
    t_last = time.perf_counter()
    net.train()
    try:
        for batch in loader:
            images = batch["images"].to(device, non_blocking=True)
            im1, im2 = images[:, 0], images[:, 1]
            n1 = n2 = None
            if photometric is not None:
                gen = torch.Generator().manual_seed(config.seed * 1_000_003 + step * 7919 + rank)
                n1, n2 = photometric(im1, im2, gen)
            # Mixed precision: float16 on CUDA, bfloat16 on CPUs (fast where the CPU has AMX / AVX512-BF16).
            amp_dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
            with torch.autocast(device.type, dtype=amp_dtype, enabled=config.amp):
                total, terms = objective(net, im1, im2, step, n1, n2)
            bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
            if bad or not torch.isfinite(total):
                raise TrainingError(
                    f"non-finite loss at step {step}: {', '.join(bad) or 'total'} "
                    f"({', '.join(f'{k}={v.item():.4g}' for k, v in terms.items())}); "
                    f"last good checkpoint: {last_path or 'none written yet'} (left untouched)")
            opt.zero_grad(set_to_none=True)
            total.backward()
            if config.optim.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
            opt.step()
            sched.step()
            step += 1
            vis = terms["visible_fraction"].item()
            collapse = collapse + 1 if vis < 0.05 else 0
            if collapse == 20 and is_main:
                log.warning("step %d: the occlusion mask marks %.1f%% of the pixels visible for 20 steps: the "
                            "forward and backward flows disagree everywhere (degenerate solution); consider a "
                            "later loss.occlusion_after_steps or occlusion 'wang'", step, 100 * vis)
            if is_main and (step % config.log_every == 0 or step == stop):
                now = time.perf_counter()
                # Six significant digits, not six decimals: a tiny geometric term must not be logged as 0.
                record = {"step": step, "lr": sched.get_last_lr()[0],
                          "steps_per_s": config.log_every / max(now - t_last, 1e-9),
                          **{k: float(f"{v.item():.6g}") for k, v in terms.items()}}
                t_last = now
                history.append(record)
                with open(metrics_file, "a") as f:
                    f.write(json.dumps(record) + "\n")
                if writer is not None:
                    for k, v in record.items():
                        if k != "step":
                            writer.add_scalar(f"train/{k}", v, step)
                bar.set_postfix({k: f"{record[k]:.3g}" for k in ("total", "census", "smooth", "visible_fraction")
                                 if k in record})
            bar.update(1)
            if is_main and config.val_every > 0 and (step % config.val_every == 0 or step == config.optim.steps):
                record = validate(step)
                if record:
                    history.append(record)
                    with open(metrics_file, "a") as f:
                        f.write(json.dumps(record) + "\n")
                    if writer is not None:
                        writer.add_scalar("val/epe", record["val_epe"], step)
                    bar.write(f"step {step}: validation EPE {record['val_epe']:.3f} px (best {best_epe:.3f})")
            if config.checkpoint_every > 0 and step % config.checkpoint_every == 0 and step != stop:
                save(step)
    except KeyboardInterrupt:
        interrupted = True
        if is_main:
            bar.write(f"interrupted: saving a checkpoint of step {step}")
    finally:
        bar.close()
    save(step)
    if writer is not None:
        writer.close()
    if world > 1:
        dist.barrier()
    return TrainResult(step=step, out_dir=out, last_checkpoint=last_path,
                       best_checkpoint=best_path if best_path.exists() else None, best_epe=best_epe,
                       history=history, interrupted=interrupted)

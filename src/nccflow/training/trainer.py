"""Training: unsupervised NccFlow training on one CPU/GPU or many GPUs (DistributedDataParallel).

:class:`Trainer` holds one run; its phases are methods with one job each: set-up and resume
(:meth:`Trainer.__init__`), one optimisation step (:meth:`Trainer.train_step`), validation
(:meth:`Trainer.validate`), checkpointing (:meth:`Trainer.save`), logging (:class:`RunLog`) and the loop that
calls them (:meth:`Trainer.run`). :func:`train` runs a whole configuration in one call; a run in parts (a given
number of steps per call) is ``Trainer(...).run(max_steps=N)``.

* Deterministic and exactly resumable: the batch of step ``s`` (indices and augmentation seeds, photometric
  augmentation included) is a pure function of (seed, s), split between the ranks; the data loader draws from
  its own generator, so the global RNG (level dropout) is used by the network alone; checkpoints hold the
  model, optimiser, schedule, gradient scaler, step, every rank's RNG state and the resolved configuration,
  so a resumed run continues the same loss curve with the default presets.
* Under DistributedDataParallel the ranks' batches together are the batch one process would draw with
  ``batch_size x world``; a non-finite loss is reduced over the ranks and stops all of them together;
  validation is shared between the ranks; the process group is destroyed at the end.
* Checkpoints are written atomically; the last ``keep_last`` and one best per validation metric are kept;
  only rank 0 writes checkpoints and logs.
* Ctrl-C saves a checkpoint of the last completed step and exits cleanly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.utils.data import ConcatDataset, DataLoader

from ..core.metrics import METRIC_NAMES, MetricAggregator
from ..core.precision import channels_last, network_input
from ..data import from_spec
from ..evaluation.evaluate import evaluate_shard, summarize
from ..inference.estimator import Estimator
from ..losses import UnsupervisedObjective
from ..models import build_model, upgrade_options
from ..models.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint, save_checkpoint, training_size
from .batches import AugmentedPairs, StepBatches, step_batch
from .config import ConfigError, OptimConfig, TrainConfig, config_from_dict, dotted_items, resolve_derived
from .distributed import Distributed
from .runfolder import RunFolder, RunFolderError
from .runlog import RunLog

__all__ = ["train", "Trainer", "TrainingError", "RunFolderError", "TrainResult", "RunLog", "find_latest_checkpoint",
           "lr_factor",
           "amp_dtype", "step_batch"]

log = logging.getLogger("nccflow.training.trainer")


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, incompatible resume); the message says what and where."""


@dataclass
class TrainResult:
    """What a run ended with. ``best`` maps each validation metric (``SET/METRIC``) to its best value and the
    checkpoint holding it; ``best_checkpoint`` is that of the first metric (``checkpoints/best.pt``)."""

    step: int
    out_dir: Path
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    best: dict = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)
    interrupted: bool = False


# ---------------------------------------------------------------------------------------------- schedule
def lr_factor(optim: OptimConfig, step: int) -> float:
    """Learning-rate multiplier at ``step``: linear warm-up, then constant, or for ``exponential`` constant
    for ``decay_after`` steps and halving every ``decay_every`` after that; never below ``min_lr / lr``."""
    f = 1.0
    if optim.warmup_steps > 0 and step < optim.warmup_steps:
        f = (step + 1) / optim.warmup_steps
    if optim.schedule == "exponential":
        f *= 0.5 ** (max(step - optim.decay_after, 0) / optim.decay_every)
    return max(f, optim.min_lr / optim.lr)


def amp_dtype(device: torch.device, enabled: bool) -> torch.dtype | None:
    """The autocast dtype of ``train.amp``: bfloat16 on CPUs and on GPUs that support it, float16 on other
    GPUs (trained with a gradient scaler); None when mixed precision is off or the device has none."""
    if not enabled:
        return None
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if device.type == "cpu":
        return torch.bfloat16
    return None


def _rng_state(device: torch.device) -> dict:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def find_latest_checkpoint(out_dir: str | os.PathLike) -> Path | None:
    """The checkpoint of the highest step in ``out_dir/checkpoints`` (None if there is none)."""
    folder = Path(out_dir) / "checkpoints"
    steps = sorted(folder.glob("step_*.pt"))
    return steps[-1] if steps else None


def _parts(dataset) -> list:
    return list(dataset.datasets) if isinstance(dataset, ConcatDataset) else [dataset]


def _split_spec(spec: str) -> list[str]:
    return [p.strip() for p in spec.split("+") if p.strip()]


def _labels(specs: list[str]) -> list[str]:
    """Short names of validation sets: the spec's dataset name, numbered when repeated."""
    names = [s.partition(":")[0].strip().lower() for s in specs]
    return [n if names.count(n) == 1 else f"{n}#{names[:i + 1].count(n)}" for i, n in enumerate(names)]


VAL_METRICS = tuple(f"{m}{s}" for m in METRIC_NAMES for s in ("", "_noc", "_occ"))


def _higher_is_better(metric: str) -> bool:
    return metric.startswith("px")


# ---------------------------------------------------------------------------------------------- trainer
class Trainer:
    """One training run (see the module docstring).

    Args:
        config: the configuration (:func:`nccflow.training.config.parse_config`); the trainer never changes it,
            and resolves its derived values itself (:func:`~nccflow.training.config.resolve_derived`) for one
            built in code.
        resume: False, True (the latest checkpoint in ``config.out_dir``) or a checkpoint path; the run then
            continues with the configuration stored in the checkpoint (only ``optim.steps`` may change).
        progress: show a progress bar (rank 0 only).
        overwrite, requested: as for :func:`train`.

    ``self.config`` is the configuration the run uses. A trainer holds the run folder's lock from its creation
    until :meth:`run` returns (and :meth:`close` releases it too, for a trainer that never runs); as a context
    manager (``with Trainer(config) as trainer: trainer.run(max_steps=3)``) it closes itself. ``Trainer(config)
    .run(max_steps=6)`` followed by ``Trainer(config, resume=True).run()`` in the same process continues the run.
    """

    def __init__(self, config: TrainConfig, resume: bool | str | os.PathLike = False, progress: bool = True,
                 overwrite: str | None = None, requested: Collection[str] | None = None) -> None:
        try:
            self.dist = Distributed.setup(config.device)
        except ValueError as e:  # a device this machine does not have
            raise ConfigError(f"device: {e}") from None
        self.folder = RunFolder(config.out_dir)
        try:
            problem = self._claim_folder(resume, overwrite) if self.dist.is_main else None
            problem = self.dist.broadcast(problem)
            if problem:
                raise RunFolderError(problem)
            state = self._resolve(config, resume, requested)
            self._build_model(state)
            self._build_data()
            self.log = RunLog(self.out, self.dist.is_main, self.config.tensorboard, progress, self.step,
                              self.config.optim.steps)
            if state is not None:
                self.log.truncate(self.step)
            if self.dist.is_main:
                self.folder.outputs.record(self.log.path)
                self.log.on_write = self.folder.outputs.record  # the manifest follows the appended log
        except BaseException:
            self.close()
            raise

    # ---- set-up and resume
    def _claim_folder(self, resume, overwrite: str | None) -> str | None:
        """Rank 0: take the run folder's lock; refuse a new run into a folder that holds another run unless
        ``overwrite`` (``move`` or ``delete``) says what to do with it; resuming another folder's checkpoint
        counts as a new run here (the two runs would mix). Returns the refusal, or None."""
        try:
            self.folder.acquire()
            held = self.folder.holds_run()
            foreign = resume not in (False, True) and not _inside(Path(resume), self.folder.out)
            if held and foreign and overwrite is None:
                self.folder.release()
                return (f"{self.folder.out}: holds another run ({held}); resuming {resume} there would mix two "
                        "runs (and rotation would delete the other's checkpoints): use another --out, or pass "
                        f"--overwrite to move the folder's run aside to {self.folder.out.name}.old-<time> first "
                        "(--overwrite --delete-old deletes it)")
            if held and (not resume or foreign):
                if overwrite is None:
                    self.folder.release()
                    return (f"{self.folder.out}: holds another run ({held}); pass --resume to continue it, or "
                            f"--overwrite to start a new run there (the old one moved to "
                            f"{self.folder.out.name}.old-<time>; with --delete-old, deleted)")
                moved = self.folder.clear(overwrite)
                log.warning("%s: the earlier run was %s", self.folder.out, f"moved to {moved}" if moved else "deleted")
            elif resume:
                self.folder.adopt_legacy()
            self.folder.remove_stale_temps()
        except RunFolderError as e:
            return str(e)
        return None

    def _checkpoint_to_resume(self, resume) -> tuple[Path, dict]:
        """The checkpoint to resume and its contents: the given one, or the latest readable one of the run (rank
        0 decides; a latest checkpoint that does not load is renamed ``*.unreadable`` when the folder's manifest
        lists it, left as it is when it does not (a user's file), never deleted, and the previous one is used)."""
        if resume is not True:
            return Path(resume), load_checkpoint(Path(resume), map_location="cpu")
        chosen, problems, state = None, [], None
        if self.dist.is_main:
            for path in sorted(self.ckpt_dir.glob("step_*.pt"), reverse=True):
                try:
                    state = load_checkpoint(path, map_location="cpu")
                except CheckpointError as e:
                    problems.append(path)
                    if not self.folder.lists(path):  # a user's file: not ours to rename
                        log.warning("resume: %s does not load (%s) and nccflow did not write it (the folder's "
                                    "manifest does not list it); left as it is, trying the previous checkpoint",
                                    path, e)
                        continue
                    aside = path.with_name(path.name + ".unreadable")
                    path.rename(aside)
                    log.warning("resume: %s, written by nccflow, no longer loads (%s); kept as %s, trying the "
                                "previous checkpoint", path, e, aside.name)
                    continue
                chosen = path
                break
            if chosen is not None and problems:
                log.warning("resume: using %s instead of the unreadable %s", chosen, problems[0].name)
        chosen = self.dist.broadcast(chosen)
        if chosen is None:
            raise TrainingError(f"--resume: no readable checkpoint in {self.ckpt_dir} to resume from")
        return chosen, state if state is not None else load_checkpoint(chosen, map_location="cpu")

    def _resolve(self, config: TrainConfig, resume, requested: Collection[str] | None) -> dict | None:
        """Settle the configuration and start step (from the checkpoint when resuming); returns its state."""
        self.out = Path(config.out_dir)
        self.ckpt_dir = self.out / "checkpoints"
        self.step, state = 0, None
        self.own_checkpoints: set[Path] = set()
        if resume:
            path, state = self._checkpoint_to_resume(resume)
            if "optimizer" not in state or "step" not in state:
                raise CheckpointError(f"{path}: a model-only checkpoint cannot be resumed (no optimiser state)")
            config = self._resumed_config(state, config, path, requested)
            self.step = int(state["step"])
            if self.step >= config.optim.steps:
                raise TrainingError(f"--resume: the run in {self.out} is already at step {self.step} and optim.steps "
                                    f"is {config.optim.steps}: nothing to train (pass --steps N with N > {self.step} "
                                    "to train further)")
            # The run's own checkpoints, by the folder's manifest (rotation deletes only those and the ones this run
            # writes): never a checkpoint copied in by hand or the resumed checkpoint of another run.
            self.own_checkpoints = self.folder.own_checkpoints(self.step) if self.dist.is_main else set()
            log.info("resuming from %s at step %d", path, self.step)
        self.config = resolve_derived(config)  # a no-op for a parsed or resumed configuration
        return state

    def _resumed_config(self, state: dict, requested: TrainConfig, path: Path,
                       keys: Collection[str] | None) -> TrainConfig:
        """The configuration a resumed run continues with: the checkpoint's, in the requested ``out_dir`` and
        with the requested ``optim.steps`` (the stored length when ``keys`` are given and hold no
        ``optim.steps``), derived values resolved with that length. Requested values that differ from it are
        reported as ignored: only those named in ``keys`` (the command line's), or every difference without
        ``keys``."""
        data = dict(state["config"])
        model = dict(data.get("model", {}))
        model["options"] = upgrade_options(model.get("name", "pwc"), model.get("options", {}),
                                           state.get("nccflow_version"))
        data["model"] = model
        saved = config_from_dict(data)
        steps = saved.optim.steps if keys is not None and "optim.steps" not in keys else requested.optim.steps
        resumed = resolve_derived(dataclasses.replace(saved, out_dir=requested.out_dir,
                                                      optim=dataclasses.replace(saved.optim, steps=steps)))
        want, used = dotted_items(requested), dotted_items(resumed)
        ignored = sorted(k for k, v in want.items() if v != used.get(k) and k not in ("out_dir", "optim.steps")
                         and (keys is None or any(k == q or k.startswith(q + ".") for q in keys)))
        if ignored and self.dist.is_main:
            log.warning("resume: continuing with the configuration stored in %s; requested changes to %s are "
                        "ignored (only optim.steps may change on resume)", path, ", ".join(ignored))
        if saved.optim.steps != steps and self.dist.is_main:
            log.warning("resume: training length changed from %d to %d steps (--steps)", saved.optim.steps, steps)
        return resumed

    def _build_model(self, state: dict | None) -> None:
        """Network, optimiser, schedule and gradient scaler; weights from the checkpoint or ``init_from``."""
        cfg, device = self.config, self.dist.device
        torch.manual_seed(cfg.seed + self.dist.rank)
        _check_model_memory(cfg, device)
        self.model = build_model(cfg.model.name, **cfg.model.options).to(device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: lr_factor(cfg.optim, s))
        self.amp_dtype = amp_dtype(device, cfg.amp)
        if cfg.amp and self.amp_dtype is None:
            log.warning("amp: no mixed precision on %s; training in float32", device)
        if self.amp_dtype is not None:
            channels_last(self.model)  # the layout of the fast low-precision convolutions (nccflow.core.precision)
        self.scaler = torch.amp.GradScaler(device.type, enabled=self.amp_dtype == torch.float16)
        self.best = {m: {"value": None, "path": None} for m in self._metric_keys()}
        if state is None and cfg.init_from:
            self._load_init(cfg.init_from)
        if state is not None:
            self.model.load_state_dict(state["state_dict"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            if state.get("scaler"):
                self.scaler.load_state_dict(state["scaler"])
            for key, best in (state.get("best") or {}).items():
                if key in self.best:
                    self.best[key] = best
            rng = (state.get("rng") or {}).get(str(self.dist.rank))
            if rng:
                _set_rng_state(rng, device)
            else:
                log.warning("resume: %s holds no RNG state for rank %d (saved with another world size?); the "
                            "level-dropout draws of this rank start afresh", state.get("step"), self.dist.rank)
        self.net = self.model
        if self.dist.world > 1:
            ids = [device.index] if device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        self.objective = UnsupervisedObjective(cfg.loss)

    def _load_init(self, path: str) -> None:
        if not resolve_checkpoint(path).is_file():  # e.g. the paper's stage 2 before its stage 1
            raise ConfigError(f"init_from: no checkpoint at {path}; the sintel and kitti presets continue the chairs "
                              "pre-training (`nccflow train --preset chairs` writes runs/chairs/checkpoints/best.pt): "
                              "train it first, or set --set init_from=PATH (init_from= trains from scratch)")
        init = load_checkpoint(resolve_checkpoint(path))
        if init["model"]["name"] != self.config.model.name:
            raise TrainingError(f"init_from {path}: holds a {init['model']['name']!r} network, the run trains "
                                f"{self.config.model.name!r}")
        try:
            self.model.load_state_dict(init["state_dict"])
        except RuntimeError as e:
            raise TrainingError(f"init_from {path}: weights do not fit the configured network ({e})") from e
        log.info("initialised the network from %s", path)

    def _synthetic_options(self) -> dict:
        options = dict(self.config.data.synthetic)
        if "size" in options:
            options["size"] = tuple(options["size"])
        return options

    def _build_data(self) -> None:
        """Training loader (checked against the crop before any step) and the validation sets."""
        cfg, d = self.config, self.dist
        train_set = from_spec(cfg.data.train, cfg.data.footage, cfg.data.warped, **self._synthetic_options())
        from ..data import SyntheticFlow

        for spec, part in zip(_split_spec(cfg.data.train), _parts(train_set)):
            if isinstance(part, SyntheticFlow):
                # unsupervised training reads only the frames; a distillation target needs the forward flow
                part.ground_truth = "forward" if cfg.data.flow_targets else "none"
            if hasattr(part, "preload"):  # a video: decoded once here, shared by the loader's forked workers
                part.preload()
            self._check_fits(spec, part)
        specs = _split_spec(cfg.data.val) if cfg.data.val else []
        self.val_sets = [(label, from_spec(spec, cfg.data.footage, cfg.data.warped, **self._synthetic_options()))
                         for label, spec in zip(_labels(specs), specs)]
        labels = {lbl for lbl, _ in self.val_sets}
        for key in self._metric_keys():
            label, _, metric = key.partition("/")
            if label not in labels:
                raise ConfigError(f"val_metrics: {key!r} names no validation set; the sets are {', '.join(labels)}")
            if metric not in VAL_METRICS:
                raise ConfigError(f"val_metrics: {key!r}: unknown metric {metric!r}; expected one of "
                                  f"{', '.join(VAL_METRICS)}")
        if cfg.data.val and cfg.data.val.strip() == cfg.data.train.strip() and d.is_main:
            log.warning("the validation set is the training set (%s): validation is not a held-out measure",
                        cfg.data.val)
        self.stop = cfg.optim.steps
        self.train_set = AugmentedPairs(train_set, cfg.augment, targets=cfg.data.flow_targets)

    def _check_fits(self, spec: str, dataset) -> None:
        """A crop larger than a dataset's frames, or a self-supervision crop that leaves nothing, is a
        :class:`ConfigError` before training starts, naming the dataset, its frame size and the crop."""
        if len(dataset) == 0:
            return
        h, w = dataset[0]["images"].shape[-2:]
        geometric = self.config.augment.geometric
        problem = geometric.crop_problem((h, w))
        if problem:
            raise ConfigError(f"augment.geometric: {problem} of the training set {spec!r}; resize to the training "
                              "size first (augment.geometric.resize_to, as the chairs/sintel/kitti presets do) or "
                              "choose a smaller crop_size")
        th, tw = geometric.crop() or (h, w)
        crop = self.config.loss.selfsup_crop
        if self.config.loss.selfsup > 0 and 2 * crop >= min(th, tw):
            raise ConfigError(f"loss.selfsup_crop: {crop} px on each side leaves nothing of the {th}x{tw} training "
                              f"pairs of {spec!r}")

    def _metric_keys(self) -> list[str]:
        """``val_metrics`` as ``SET/METRIC`` keys (a bare ``METRIC`` refers to the first validation set)."""
        specs = _split_spec(self.config.data.val) if self.config.data.val else []
        first = _labels(specs)[0] if specs else ""
        return [m if "/" in m else f"{first}/{m}" for m in self.config.val_metrics] if specs else []

    def loader(self, stop: int) -> DataLoader:
        """The training batches from the current step to ``stop`` (one per step, this rank's share)."""
        cfg, d = self.config, self.dist
        sampler = StepBatches(len(self.train_set), cfg.optim.batch_size, cfg.seed, self.step, stop, d.rank, d.world)
        # Its own generator: creating the loader's iterator must not draw from the global RNG (level dropout),
        # or a resumed run would diverge from the uninterrupted one.
        return DataLoader(self.train_set, batch_sampler=sampler, num_workers=cfg.data.workers,
                          pin_memory=d.device.type == "cuda",
                          generator=torch.Generator().manual_seed(cfg.seed * 7919 + d.rank))

    # ---- one step
    def train_step(self, batch: dict) -> dict:
        """One optimisation step on a batch from the loader; returns the objective's terms (detached), also kept
        as floats in ``host_terms`` (read in the step's one host synchronisation).
        A non-finite loss on any rank raises :class:`TrainingError` on every rank, before the update."""
        device = self.dist.device
        images = batch["images"].to(device, non_blocking=True)
        net = batch.get("net_images")
        net = net.to(device, non_blocking=True) if net is not None else images
        x1, x2, n1, n2 = (network_input(x, self.model) for x in (images[:, 0], images[:, 1], net[:, 0], net[:, 1]))
        targets = None
        if "flow" in batch:
            targets = {k: batch[k].to(device, non_blocking=True) for k in ("flow", "valid")}
        with torch.autocast(device.type, dtype=self.amp_dtype or torch.float32, enabled=self.amp_dtype is not None):
            total, terms = self.objective(self.net, x1, x2, self.step, n1, n2, targets)
        # One host synchronisation per step for all terms (each bool() or item() of a CUDA tensor is one).
        values = torch.stack([total.detach(), *(v.to(total.device) for v in terms.values())]).tolist()
        self.host_terms = dict(zip(terms, values[1:]))  # what logging and the collapse watch read: no more syncs
        finite = all(math.isfinite(v) for v in values)
        if not self.dist.all_true(finite):
            bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
            where = (f"{', '.join(bad) or 'total'} ({', '.join(f'{k}={v.item():.4g}' for k, v in terms.items())})"
                     if not finite else f"on another rank (rank {self.dist.rank} was finite)")
            raise TrainingError(f"non-finite loss at step {self.step}: {where}; last good checkpoint: "
                                f"{find_latest_checkpoint(self.out) or 'none written yet'} (left untouched)")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        if self.config.optim.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.optim.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.step += 1
        return terms

    # ---- validation
    def validate(self) -> dict | None:
        """Evaluate every validation set (the first ``data.val_max_samples`` pairs of each, or all), shared
        between the ranks, at the training size; keep the best checkpoint of every metric in
        ``val_metrics``. Returns ``{"step", "val": {SET: {metric: value}}}`` (per-image means) on every rank,
        or None without validation sets."""
        if not self.val_sets:
            return None
        d, cfg = self.dist, self.config
        # The size a checkpoint of this run will be evaluated at by `nccflow eval` (one definition for both).
        estimator = Estimator(self.model, device=d.device, size=training_size(cfg.to_dict()),
                              precision="float32")  # validation figures are float32, the reference
        results = {}
        try:
            for label, dataset in self.val_sets:
                limit = cfg.data.val_max_samples
                count = len(dataset) if limit is None else min(limit, len(dataset))
                agg, rows = evaluate_shard(estimator, dataset, range(count)[d.rank::d.world], progress=False)
                parts = d.gather((agg, rows))
                merged = MetricAggregator.merged([a for a, _ in parts if len(a)])
                results[label] = summarize(merged, [r for _, rs in parts for r in rs])["image"]
        finally:
            self.model.train()
        record = {"step": self.step, "val": {k: {m: results[k][m] for m in VAL_METRICS if m in results[k]}
                                             for k in results}}
        for key in self._metric_keys():
            label, _, metric = key.partition("/")
            self._keep_best(key, results[label][metric])
        return record

    def _keep_best(self, key: str, value: float) -> None:
        best = self.best[key]
        better = best["value"] is None or (value > best["value"] if _higher_is_better(key.partition("/")[2])
                                           else value < best["value"])
        if not better or math.isnan(value):
            return
        path = self.ckpt_dir / ("best.pt" if key == self._metric_keys()[0] else f"best-{key.replace('/', '-')}.pt")
        self.best[key] = {"value": value, "path": str(path)}
        if self.dist.is_main:
            self._write(path, best=self.best, metric=key)

    # ---- checkpoints
    def save(self, gather_rng: bool = True) -> Path | None:
        """Write ``checkpoints/step_NNNNNNNN.pt`` of the current step (rank 0; every rank's RNG state is
        gathered first, a collective all ranks enter) and keep the last ``keep_last``; returns the path."""
        states = self.dist.gather(_rng_state(self.dist.device)) if gather_rng else [_rng_state(self.dist.device)]
        if not self.dist.is_main:
            return None
        cfg = self.config
        path = self._write(self.ckpt_dir / f"step_{self.step:08d}.pt", optimizer=self.optimizer.state_dict(),
                           scheduler=self.scheduler.state_dict(), scaler=self.scaler.state_dict(),
                           rng={str(r): s for r, s in enumerate(states)}, best=self.best)
        self.own_checkpoints.add(path)
        # Rotation deletes only this run's own checkpoints (by the manifest; the folder holds no other run's).
        for old in sorted(self.own_checkpoints)[:-cfg.keep_last]:
            removed, kept = self.folder.outputs.remove_owned([old])  # only if unchanged since it was written
            if kept:
                log.warning("%s: changed since this run wrote it; not deleted by rotation", old)
            self.own_checkpoints.discard(old)
        return path

    def _write(self, path: Path, **extra) -> Path:
        """Write a checkpoint of the current weights; a failed write (full disk) is one :class:`TrainingError`
        naming the folder, and leaves the previous checkpoints as they were."""
        cfg = self.config
        try:
            return save_checkpoint(path, cfg.model.name, cfg.model.options, self.model.state_dict(),
                                   folder=self.folder.outputs, step=self.step, config=cfg.to_dict(), **extra)
        except OSError as e:
            last = max(self.own_checkpoints, default=None)
            raise TrainingError(f"could not write {path.name} in {path.parent}: {e.strerror or e}; "
                                f"the previous checkpoint ({last or 'none written yet'}) is intact") from e

    # ---- the loop
    def _log_step(self, elapsed: float, steps: int) -> None:
        # Six significant digits, not six decimals: a tiny geometric term must not be logged as 0.
        record = {"step": self.step, "lr": self.scheduler.get_last_lr()[0], "steps_per_s": steps / max(elapsed, 1e-9),
                  **{k: float(f"{v:.6g}") for k, v in self.host_terms.items()}}
        self._record(record)
        self.log.bar.set_postfix({k: f"{record[k]:.3g}" for k in ("total", "census", "smooth", "visible_fraction")
                                  if k in record})

    def _record(self, record: dict) -> None:
        try:
            self.log.record(record)
        except OSError as e:
            raise TrainingError(f"could not append to {self.log.path}: {e.strerror or e}; the checkpoints written so "
                                "far are intact") from e

    def _watch_collapse(self) -> None:
        vis = self.host_terms["visible_fraction"]
        self._collapse = self._collapse + 1 if vis < 0.05 else 0
        if self._collapse == 20 and self.dist.is_main:
            log.warning("step %d: the occlusion mask marks %.1f%% of the pixels visible for 20 steps: the forward "
                        "and backward flows disagree everywhere (degenerate solution); consider a later "
                        "loss.occlusion_after_steps or occlusion 'wang'", self.step, 100 * vis)

    def _announce(self) -> None:
        cfg, d = self.config, self.dist
        if not d.is_main:
            return
        device = d.device
        log.info("device: %s%s; world size %d; batch %d per process, effective batch %d; learning rate %g%s",
                 device, f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else " (no CUDA)",
                 d.world, cfg.optim.batch_size, cfg.optim.batch_size * d.world, cfg.optim.lr,
                 f"; mixed precision {self.amp_dtype}" if self.amp_dtype else "")
        self.out.mkdir(parents=True, exist_ok=True)
        try:
            self.folder.outputs.write_bytes(self.out / "config.json", json.dumps(cfg.to_dict(), indent=2))
        except OSError as e:
            raise TrainingError(f"could not write config.json in {self.out}: {e.strerror or e}") from e
        log.debug("resolved configuration:\n%s", json.dumps(cfg.to_dict(), indent=2))

    def run(self, max_steps: int | None = None, deadline: float | None = None) -> TrainResult:
        """Train from the current step to ``optim.steps``, validating and checkpointing as configured; returns a
        :class:`TrainResult`. With ``max_steps``, stop after that many steps of this call, saving a checkpoint
        there (the schedule still follows ``optim.steps``): a run in parts, each resumable. With ``deadline`` (a
        :func:`time.monotonic` time), stop after the first step that ends past it, saving a checkpoint there
        (:attr:`TrainResult.step` says where).

        The run folder's lock is released when ``run`` returns (or raises), so that another :class:`Trainer`
        (``resume=True``), in this process or another, may continue the run; a later ``run`` of this trainer
        takes the lock again (refused if another run holds the folder meanwhile)."""
        d = self.dist
        if d.is_main and not self.folder.owned:
            self.folder.acquire()
        try:
            return self._run(max_steps, deadline)
        finally:
            if d.is_main:
                self.folder.release()

    def _run(self, max_steps: int | None, deadline: float | None) -> TrainResult:
        cfg, d = self.config, self.dist
        stop = self.stop if max_steps is None else min(self.stop, self.step + max_steps)
        self._announce()
        self.log.open_bar(self.step)  # a later part of a run in parts gets a bar of its own
        self._collapse, interrupted, last = 0, False, None
        if self.step >= stop and d.is_main:
            log.info("the run is already at step %d of %d: nothing to train", self.step, stop)
        t_last, steps_since = time.perf_counter(), 0
        self.net.train()
        try:
            for batch in self.loader(stop):
                self.train_step(batch)
                steps_since += 1
                self._watch_collapse()
                if self.step % cfg.log_every == 0 or self.step == stop:
                    now = time.perf_counter()
                    if d.is_main:
                        self._log_step(now - t_last, steps_since)
                    t_last, steps_since = now, 0
                self.log.bar.update(1)
                if cfg.val_every > 0 and (self.step % cfg.val_every == 0 or self.step == cfg.optim.steps):
                    self._after_validation(self.validate())
                if cfg.checkpoint_every > 0 and self.step % cfg.checkpoint_every == 0 and self.step != stop:
                    last = self.save() or last
                if deadline is not None and self.step < stop and self.dist.broadcast(time.monotonic() >= deadline):
                    break
        except KeyboardInterrupt as e:
            interrupted = True
            if d.is_main:
                self.log.bar.write(f"interrupted{' by ' + str(e) if str(e) else ''}: saving a checkpoint of step "
                                   f"{self.step}")
        finally:
            self.log.close()
            self._record_tensorboard()
        # After Ctrl-C the ranks may stand at different points: no collective then.
        last = self.save(gather_rng=not interrupted or d.world == 1) or last
        first = self._metric_keys()[0] if self._metric_keys() else None
        best_path = self.best[first]["path"] if first and self.best[first]["path"] else None
        return TrainResult(step=self.step, out_dir=self.out, last_checkpoint=last if d.is_main else None,
                           best_checkpoint=Path(best_path) if best_path else None, best=dict(self.best),
                           history=self.log.history, interrupted=interrupted)

    def _after_validation(self, record: dict | None) -> None:
        if record is None or not self.dist.is_main:
            return
        self._record(record)
        text = "; ".join(f"{k} EPE {v['epe']:.3f}" for k, v in record["val"].items())
        self.log.bar.write(f"step {self.step}: validation {text}")

    def _record_tensorboard(self) -> None:
        """The TensorBoard event files this process wrote (their names hold the host and pid) join the manifest."""
        if self.dist.is_main and self.config.tensorboard:
            pid = f".{os.getpid()}."
            for p in (self.out / "tensorboard").glob("events.out.tfevents.*"):
                if pid in p.name and p.is_file() and not p.is_symlink():
                    self.folder.outputs.record(p)

    def close(self) -> None:
        """Release the run folder and leave the process group (if this trainer joined it)."""
        self.folder.release()
        self.dist.close()

    def __enter__(self) -> Trainer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def train(config: TrainConfig, resume: bool | str | os.PathLike = False, progress: bool = True,
          overwrite: str | None = None, requested: Collection[str] | None = None, max_steps: int | None = None,
          deadline: float | None = None) -> TrainResult:
    """Run (or resume) training as configured; returns a :class:`TrainResult` (see :class:`Trainer`).

    Args:
        config: the resolved configuration (see :mod:`nccflow.training.config`).
        resume: False, True (the latest checkpoint in ``config.out_dir``) or a checkpoint path.
        progress: show a progress bar (rank 0 only).
        overwrite: for a new run into a folder that holds another run: ``"move"`` it aside or ``"delete"`` it
            (otherwise such a run is refused).
        requested: the configuration keys the user set (dotted, :attr:`ParsedConfig.requested
            <nccflow.training.config.ParsedConfig.requested>`); on resume only those are reported as ignored, and
            without ``optim.steps`` among them the run keeps its stored length. None: every difference from the
            stored configuration is reported, and ``config.optim.steps`` is the length.
        max_steps, deadline: end this sitting early, as :meth:`Trainer.run` does (a checkpoint is saved there).
    """
    with _sigterm_as_interrupt(), Trainer(config, resume, progress, overwrite, requested) as trainer:
        return trainer.run(max_steps=max_steps, deadline=deadline)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (what schedulers and ``kill`` send first) stops training as Ctrl-C does: a checkpoint of the last
    completed step is saved and the folder's lock released. Only in the main thread (signals need it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _inside(path: Path, folder: Path) -> bool:
    try:
        return folder.resolve() in path.resolve().parents
    except OSError:
        return False


def _check_model_memory(cfg: TrainConfig, device: torch.device) -> None:
    """Refuse network options whose weights, gradients and Adam state alone (4 copies of float32 parameters)
    exceed the device's available memory, counted on PyTorch's ``meta`` device (nothing is allocated)."""
    try:
        with torch.device("meta"):
            params = sum(p.numel() for p in build_model(cfg.model.name, **cfg.model.options).parameters())
    except (TypeError, ValueError) as e:
        raise ConfigError(f"model.options: {e}") from None
    from ..core.devices import available_memory

    need, free = 16 * params, available_memory(device)
    if free is not None and need > free:
        raise ConfigError(f"model.options: the network {cfg.model.options} has {params / 1e6:,.0f} M parameters; "
                          f"their weights, gradients and Adam state alone take {need / 2**30:,.1f} GiB, more than the "
                          f"{free / 2**30:,.1f} GiB available on {device}")

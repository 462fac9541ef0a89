"""Training configuration: typed frozen dataclasses, named presets, YAML files and ``key=value`` overrides.

One source of truth: a preset gives a complete :class:`TrainConfig`; a YAML file, then typed updates (the
command line's own flags) and then ``--set section.key=value`` overrides are merged on top, each by building new
instances (every configuration dataclass is frozen). :func:`parse_config` does all of it in one pass and returns
a :class:`ParsedConfig`: the typed configuration, with its derived values resolved (:func:`resolve_derived`),
and the dotted keys the user set. Every key is checked against the dataclasses' type hints, including the items
of tuples and fields whose default is ``None``; numbers written as strings (YAML 1.1 reads ``1e-4`` as one) are
parsed; the free-form sections ``model.options`` and ``data.synthetic`` are checked against the network's and
the synthetic generator's own parameters; and :func:`validate` rejects impossible values. Every mistake is one
:class:`ConfigError` naming the key. The resolved configuration is stored, as plain data, in every checkpoint,
and :func:`config_from_dict` reads it back.

The three presets of the paper's protocol (``chairs``, ``sintel``, ``kitti``), the CPU preset for the built-in
data (``synthetic``) and the CPU preset for a user's own clips (``footage``) are defined here;
``docs/recipes.md`` documents them against UFlow's and the NccFlow authors' settings in a fidelity table that
``tests/test_fidelity_table.py`` checks against these values.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import re
import types
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path

import yaml

from ..data.augment import GeometricConfig, PhotometricConfig
from ..data.cleaning import CleaningConfig
from ..data.warped import WarpConfig
from ..losses.objective import LossConfig
from ..models.checkpoint import plain_data

__all__ = ["ModelConfig", "DataConfig", "AugmentConfig", "OptimConfig", "TrainConfig", "PRESETS", "ParsedConfig",
           "preset", "parse_config", "load_config", "config_from_dict", "validate",
           "resolve_derived", "dotted_items", "ConfigError"]


class ConfigError(ValueError):
    """An unknown preset or key, a value of the wrong type or an impossible value; names the key."""


@dataclass(frozen=True)
class ModelConfig:
    """Network name in the registry (:func:`nccflow.models.build_model`) and its keyword options."""

    name: str = "pwc"
    options: dict = field(default_factory=dict)


@dataclass(frozen=True)
class DataConfig:
    """Training and validation data as dataset spec strings (see :mod:`nccflow.data.spec`).

    Attributes:
        train: spec of the training data; ``+`` joins several datasets into one mix.
        val: spec of the validation data (must have ground truth), or empty for none. Each ``+``-separated
            part is a validation set of its own, reported and selected on separately.
        synthetic: :class:`nccflow.data.SyntheticConfig` overrides for ``synthetic`` specs (e.g. size).
        footage: how ``video`` and ``frames`` specs are cleaned (scene cuts, letterbox bars, static pairs).
        warped: the motions of ``warped`` specs (:class:`nccflow.data.WarpConfig`: translation range, rotation,
            zoom, moving objects), e.g. ``data.warped.translation=[0,24]`` for a first stage of small motion.
        workers: DataLoader workers per process.
        val_max_samples: evaluate only the first N pairs of each validation set; None for the whole set.
        flow_targets: training parts that carry a flow (``teacher`` and ``warped`` specs, ``synthetic`` scenes)
            pass it to the objective as the ``distill`` term's target; parts without one get none (their pixels
            are not valid). False: every part gives frames only, as unsupervised training needs.
    """

    train: str = "synthetic:2000:0"
    val: str = "synthetic:64:1000"
    synthetic: dict = field(default_factory=dict)
    footage: CleaningConfig = field(default_factory=CleaningConfig)
    warped: WarpConfig = field(default_factory=WarpConfig)
    workers: int = 2
    val_max_samples: int | None = 64
    flow_targets: bool = False


@dataclass(frozen=True)
class AugmentConfig:
    """What :class:`nccflow.training.batches.AugmentedPairs` applies to every training sample: the geometric
    augmentation, then (when ``photometric``) the photometric one with ``photometric_options``."""

    photometric: bool = True
    photometric_options: PhotometricConfig = field(default_factory=PhotometricConfig)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)


@dataclass(frozen=True)
class OptimConfig:
    """Adam with a constant or exponentially decaying learning rate.

    ``schedule="exponential"`` keeps ``lr`` for ``decay_after`` steps and then halves it every
    ``decay_every`` steps (continuously, as UFlow's ``lr_decay_type='exponential'``), never below ``min_lr``;
    a linear warm-up of ``warmup_steps`` comes first. ``batch_size`` is per process: the effective batch under
    DistributedDataParallel is ``batch_size * world_size``.
    """

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    schedule: str = "constant"
    decay_after: int = 0
    decay_every: int = 50_000
    min_lr: float = 1e-8
    warmup_steps: int = 0
    steps: int = 1000
    batch_size: int = 1
    grad_clip: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs.

    Attributes:
        selfsup_start_fraction: when set, self-supervision starts (``loss.selfsup_start_step``) at this
            fraction of ``optim.steps`` (UFlow: half of training), and this knob wins over
            ``loss.selfsup_start_step``; None keeps ``loss.selfsup_start_step``. Resolved by
            :func:`resolve_derived` (see there, also for resumed runs).
        init_from: a checkpoint whose network weights start a new run (the optimiser starts fresh).
        amp: mixed precision: bfloat16 autocast on CPUs and on GPUs that support it, float16 with a gradient
            scaler on other GPUs, with the network and its inputs in channels-last memory (the layout of the fast
            low-precision convolutions); flows, warping grids and losses stay float32.
        val_every: validate every N steps (0: never); val_metrics: the metrics to keep a best checkpoint for,
            as ``SET/METRIC`` (``sintel-clean/epe``) or ``METRIC`` for the first set (see
            :meth:`nccflow.training.trainer.Trainer.validate`); the first one is ``checkpoints/best.pt``.
    """

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    selfsup_start_fraction: float | None = 0.5
    init_from: str = ""
    out_dir: str = "runs/nccflow"
    seed: int = 0
    device: str = "auto"
    amp: bool = False
    log_every: int = 10
    val_every: int = 500
    val_metrics: tuple[str, ...] = ("epe",)
    checkpoint_every: int = 500
    keep_last: int = 3
    tensorboard: bool = True

    def to_dict(self) -> dict:
        """The configuration as plain data (nested dicts, lists for tuples): what checkpoints store."""
        return plain_data(asdict(self), strict=False)


# ---------------------------------------------------------------------------------------------- presets
# CPU-sized PWC-Net for the built-in data: a quarter of UFlow's decoder widths, with the head, initialisation
# and zero-initialised flow heads of nccflow 0.1 (the shipped synthetic-cpu model was trained with them).
SMALL_PWC = {"channels": 16, "decoder_widths": [32, 32, 24, 16, 8], "refine_widths": [32, 32, 32, 24, 16, 8],
             "flow_head": "dense", "init": "torch", "zero_heads": True}

# UFlow's photometric augmentation (uflow_augmentation.photometric_augmentation defaults): a random colour
# channel permutation (all six, always drawn) and a hue rotation of up to half a turn; nothing else.
UFLOW_PHOTOMETRIC = PhotometricConfig(prob_channel_swap=1.0, max_hue_delta=0.5, brightness_delta=0.0,
                                      contrast_range=(1.0, 1.0), saturation_range=(1.0, 1.0), max_noise_std=0.0)


# UFlow's epoch (uflow_flags.epoch_length): uflow_main decides once per epoch, from the step at its start, which
# occlusion estimates are active (step > occ_after_num_steps = 0), so masking is off for the first 1000 steps of
# every stage (the step restarts at 0 with init_checkpoint_dir, reset_global_step).
UFLOW_EPOCH = 1000


def _paper(train: str, val: str, size: tuple[int, int], flip_ud: float, out: str, **fields) -> TrainConfig:
    """What the three paper presets share: UFlow's network and constants, the paper's loss weights, the
    authors' ('released') normalisation of the geometric losses, resize to the training size, UFlow's
    photometric augmentation, batch 1, validation on the whole validation sets; ``fields`` are the stage's own
    :class:`TrainConfig` fields."""
    return TrainConfig(data=DataConfig(train=train, val=val, workers=4, val_max_samples=None),
                       augment=AugmentConfig(photometric=True, photometric_options=UFLOW_PHOTOMETRIC,
                                             geometric=GeometricConfig(resize_to=size, crop_size=None,
                                                                       prob_flip_lr=0.0, prob_flip_ud=flip_ud)),
                       val_every=5000, checkpoint_every=5000, out_dir=out, **fields)


def _chairs() -> TrainConfig:
    """Stage 1 (pre-training) of Section V-A: UFlow's FlyingChairs setting (1e6 steps at a constant 1e-4,
    which is also what the paper states), self-supervision from step 5e5 with a 1e5-step ramp."""
    return _paper("chairs:data/FlyingChairs_release:train", "chairs:data/FlyingChairs_release:val", (384, 512),
                  0.0, "runs/chairs",
                  optim=OptimConfig(lr=1e-4, schedule="constant", steps=1_000_000, batch_size=1),
                  loss=LossConfig(smooth=4.0, smooth_order=1, occlusion="wang", penalty="released",
                                  occlusion_after_steps=UFLOW_EPOCH, selfsup_ramp_steps=100_000),
                  selfsup_start_fraction=0.5)


# Where the chairs preset writes its best checkpoint: the start of both stage-2 presets (Section V-A).
CHAIRS_CHECKPOINT = "runs/chairs/checkpoints/best.pt"


def _training_stage(train: str, val: str, size: tuple[int, int], flip_ud: float, out: str, smooth: float,
                    order: int, occlusion: str, val_metrics: tuple[str, ...]) -> TrainConfig:
    """Stage 2 of Section V-A, from the paper and the authors' code where they differ from UFlow: "the
    learning rate decays 0.5 times per 200 epochs from 1e-4 to 1e-8" (epochs of 1000 steps; the authors' code:
    constant for 3e5 steps, then halving every 2e5, 4e6 steps in all), self-supervision from step 1e5 with a
    1e5-step ramp (authors' code); UFlow's per-dataset smoothness and occlusion; initialised from the chairs
    preset's best checkpoint (``init_from``), as UFlow and the authors chain the stages."""
    return _paper(train, val, size, flip_ud, out,
                  init_from=CHAIRS_CHECKPOINT,  # the protocol's chain; training says so in one line when it is missing
                  optim=OptimConfig(lr=1e-4, schedule="exponential", decay_after=300_000, decay_every=200_000,
                                    min_lr=1e-8, steps=4_000_000, batch_size=1),
                  selfsup_start_fraction=None,
                  loss=LossConfig(smooth=smooth, smooth_order=order, occlusion=occlusion, penalty="released",
                                  occlusion_after_steps=UFLOW_EPOCH, selfsup_start_step=100_000,
                                  selfsup_ramp_steps=100_000),
                  val_metrics=val_metrics)


def _sintel() -> TrainConfig:
    return _training_stage("sintel:data/Sintel:training",
                           "sintel-clean:data/Sintel:training+sintel-final:data/Sintel:training", (448, 1024), 0.5,
                           "runs/sintel", 4.0, 1, "wang", ("sintel-clean/epe", "sintel-final/epe"))


def _kitti() -> TrainConfig:
    # UFlow and the authors train on image_2 of the multi-view training *and* testing sequences, frames 9-12 left out.
    return _training_stage("kitti-multiview:data/KITTI2015_multiview:all", "kitti2015:data/KITTI2015:training",
                           (640, 640), 0.0, "runs/kitti", 2.0, 2, "brox", ("kitti2015/epe", "kitti2015/flall"))


def _synthetic() -> TrainConfig:
    """The built-in data at a size where a CPU run is useful (its own short schedule, not the paper's). One
    step's time before and after self-supervision starts (half of training) is measured by
    ``experiments/synthetic_cpu_facts.py`` (output beside it)."""
    return TrainConfig(model=ModelConfig("pwc", dict(SMALL_PWC)),
                       data=DataConfig(train="synthetic:4000:0", val="synthetic:64:1000",
                                       synthetic={"size": [96, 128]}, workers=2, val_max_samples=64),
                       augment=AugmentConfig(photometric=False, geometric=GeometricConfig(prob_flip_lr=0.0)),
                       optim=OptimConfig(lr=2e-4, schedule="constant", steps=3000, batch_size=4),
                       loss=LossConfig(occlusion="wang", occlusion_after_steps=500, selfsup_crop=8),
                       val_every=250, checkpoint_every=500, out_dir="runs/synthetic")


# The motion range of the footage preset's synthetic scenes (fractions of the width; at 256x384 objects move up to
# 115 px, the camera up to 46 px): real video moves 20-200 px per pair at large strides and in fast pans
# (docs/real-motion.md), far beyond SyntheticConfig's defaults (1/8 and 1/40).
FOOTAGE_SYNTHETIC_MOTION = {"max_motion": 0.3, "background_motion": 0.12}


def _footage() -> TrainConfig:
    """A user's own clips on a CPU, starting from the shipped ``synthetic-cpu`` network: the full NccFlow
    objective (authors' normalisation of the geometric losses) on random 256x384 crops of the footage (left-right
    flips, scale 0.5-1.25: a smaller scale shows a crop more of the scene and of its motion), cleaned of cuts,
    letterbox bars and static pairs.
    ``data.train`` is a placeholder: name the clips with ``--train`` (``video:a.mp4+frames:b/``; a part with
    ``:K`` pairs frame t with frame t + K, for larger motions), optionally mixed with ``synthetic`` data, which is
    rendered at the crop size with motions over the real range (:data:`FOOTAGE_SYNTHETIC_MOTION`). Validation:
    synthetic pairs with ground truth at 96x128 would need another size, so the preset validates on 256x384
    synthetic pairs; the label-free figures of ``nccflow eval`` on held-out clips are the measure for real
    footage."""
    return TrainConfig(model=ModelConfig("pwc", dict(SMALL_PWC)), init_from="synthetic-cpu",
                       data=DataConfig(train="frames:data/footage", val="synthetic:32:1000",
                                       synthetic={"size": [256, 384], **FOOTAGE_SYNTHETIC_MOTION},
                                       footage=CleaningConfig(skip_static=True), workers=2, val_max_samples=32),
                       augment=AugmentConfig(photometric=True,
                                             geometric=GeometricConfig(crop_size=(256, 384), prob_flip_lr=0.5,
                                                                       scale_range=(0.5, 1.25))),
                       optim=OptimConfig(lr=1e-4, schedule="constant", steps=3000, batch_size=2),
                       loss=LossConfig(occlusion="wang", penalty="released", selfsup_crop=16, selfsup_ramp_steps=200),
                       selfsup_start_fraction=0.7, val_every=500, checkpoint_every=250, keep_last=40,
                       out_dir="runs/footage")


PRESETS = {"chairs": _chairs, "sintel": _sintel, "kitti": _kitti, "synthetic": _synthetic, "footage": _footage}


def preset(name: str) -> TrainConfig:
    """The :class:`TrainConfig` of a named preset (``chairs``, ``sintel``, ``kitti``, ``synthetic``,
    ``footage``), as defined: not yet validated, derived values not resolved (:func:`parse_config` does both)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(PRESETS)}")
    return PRESETS[name]()


# ---------------------------------------------------------------------------------------------- typing
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _describe(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _number(value, target: type, key: str):
    """int or float from a number or a numeric string (``"1e-4"``, ``"1e6"``); never from a bool."""
    if isinstance(value, str) and _NUMBER.match(value.strip()):
        value = float(value) if any(c in value for c in ".eE") else int(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}: expected {'an integer' if target is int else 'a number'}, got {value!r}")
    if target is int:
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(value)
    return float(value)


def _coerce(value, tp, key: str):
    """``value`` converted to the type hint ``tp``, or a :class:`ConfigError` naming ``key``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _coerce(value, inner[0], key)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for {tp.__name__}, got {value!r}")
        return _merge(tp(), value, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if tp in (int, float):
        return _number(value, tp, key)
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{key}: expected a string, got {value!r}")
    if tp is dict or origin is dict:
        if isinstance(value, dict):
            return dict(value)
        raise ConfigError(f"{key}: expected a mapping, got {value!r}")
    if origin in (tuple, list) or tp in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} items, got {len(value)} ({list(value)})")
            items = [_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item = args[0] if args else None
            items = [v if item is None else _coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if (origin or tp) is tuple else items
    raise ConfigError(f"{key}: unsupported type {_describe(tp)}")


def _merge(instance, updates: dict, prefix: str = ""):
    """A copy of dataclass ``instance`` with ``updates`` (nested dicts) applied, every key and value checked."""
    if not isinstance(updates, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {updates!r}")
    hints = typing.get_type_hints(type(instance))
    names = [f.name for f in dataclasses.fields(instance)]
    changes = {}
    for key, value in updates.items():
        full = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            raise ConfigError(f"unknown configuration key {full!r}; valid keys here: {', '.join(sorted(names))}")
        current = getattr(instance, key)
        if dataclasses.is_dataclass(current):
            changes[key] = _merge(current, value, full) if isinstance(value, dict) else _coerce(value, hints[key], full)
        elif isinstance(current, dict) and isinstance(value, dict):  # free-form sections: update, not replace
            changes[key] = {**current, **value}
        else:
            changes[key] = _coerce(value, hints[key], full)
    try:
        return dataclasses.replace(instance, **changes)
    except (ValueError, TypeError) as e:  # a section's own __post_init__ check
        raise ConfigError(f"{prefix or 'config'}: {e}") from e


# ---------------------------------------------------------------------------------------------- checks
def _check_model_options(config: TrainConfig) -> dict:
    """``model.options`` checked against the network's parameters, values converted to their defaults' types."""
    from ..models import MODELS

    name = config.model.name
    if name not in MODELS:
        raise ConfigError(f"model.name: unknown model {name!r}; registered: {', '.join(sorted(MODELS))}")
    params = inspect.signature(MODELS[name]).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return config.model.options
    checked = {}
    for key, value in config.model.options.items():
        if key not in params:
            raise ConfigError(f"unknown configuration key 'model.options.{key}': not an option of model {name!r}; "
                              f"valid: {', '.join(params)}")
        default = params[key].default
        if isinstance(default, (bool, int, float, str)) and default is not None:
            checked[key] = _coerce(value, type(default), f"model.options.{key}")
        else:
            checked[key] = value
    return checked


SYNTHETIC_MAX_SIDE = 8192


def _check_synthetic(config: TrainConfig) -> dict:
    """``data.synthetic`` checked against :class:`nccflow.data.SyntheticConfig`, as plain data of its types."""
    from ..data import SyntheticConfig

    checked = _merge(SyntheticConfig(), config.data.synthetic, "data.synthetic")
    size, objects, radii = checked.size, checked.num_objects, checked.object_size
    # 16 px: the smallest frame the scenes are drawn in; 8192: beyond it one pair no longer fits a machine's memory
    _require(len(size) == 2 and all(16 <= v <= SYNTHETIC_MAX_SIDE for v in size), "data.synthetic.size",
             f"two integers (H, W) in [16, {SYNTHETIC_MAX_SIDE}]", list(size))
    _require(0 <= objects[0] <= objects[1], "data.synthetic.num_objects", "two integers 0 <= min <= max",
             list(objects))
    _require(0 < radii[0] <= radii[1] <= 1, "data.synthetic.object_size", "two fractions 0 < min <= max <= 1",
             list(radii))
    for key in ("max_motion", "background_motion", "max_rotation", "max_scale", "max_shear", "photometric"):
        _require(getattr(checked, key) >= 0, f"data.synthetic.{key}", "a number >= 0", getattr(checked, key))
    _require(0 <= checked.procedural_fraction <= 1, "data.synthetic.procedural_fraction", "a probability in [0, 1]",
             checked.procedural_fraction)
    return {k: plain_data(getattr(checked, k), strict=False) for k in config.data.synthetic}


def _require(ok: bool, key: str, expected: str, value) -> None:
    if not ok:
        raise ConfigError(f"{key}: expected {expected}, got {value!r}")


def validate(config: TrainConfig) -> TrainConfig:
    """Check the values that types cannot (ranges, choices, the free-form sections); returns a copy of ``config``
    with ``model.options`` and ``data.synthetic`` converted to their types, or raises :class:`ConfigError`."""
    o, d, g = config.optim, config.data, config.augment.geometric
    _require(o.batch_size >= 1, "optim.batch_size", "an integer >= 1", o.batch_size)
    _require(o.steps >= 1, "optim.steps", "an integer >= 1", o.steps)
    _require(o.lr > 0, "optim.lr", "a positive number", o.lr)
    _require(all(0 <= b < 1 for b in o.betas), "optim.betas", "two numbers in [0, 1)", list(o.betas))
    _require(o.schedule in ("constant", "exponential"), "optim.schedule", "'constant' or 'exponential'", o.schedule)
    _require(o.decay_every >= 1, "optim.decay_every", "an integer >= 1", o.decay_every)
    for key in ("decay_after", "warmup_steps"):
        _require(getattr(o, key) >= 0, f"optim.{key}", "an integer >= 0", getattr(o, key))
    _require(0 <= o.min_lr <= o.lr, "optim.min_lr", f"a number in [0, optim.lr = {o.lr}]", o.min_lr)
    _require(o.grad_clip >= 0, "optim.grad_clip", "a number >= 0 (0: no clipping)", o.grad_clip)
    _require(bool(d.train.strip()), "data.train", "a dataset spec", d.train)
    _require(d.workers >= 0, "data.workers", "an integer >= 0", d.workers)
    _require(d.val_max_samples is None or d.val_max_samples >= 1, "data.val_max_samples",
             "an integer >= 1 or null (the whole set)", d.val_max_samples)
    _require(re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", config.device) is not None, "device",
             "auto, cpu, cuda, cuda:N or mps", config.device)
    for key in ("log_every", "val_every", "checkpoint_every"):
        _require(getattr(config, key) >= 0, key, "an integer >= 0", getattr(config, key))
    _require(config.log_every >= 1, "log_every", "an integer >= 1", config.log_every)
    _require(config.keep_last >= 1, "keep_last", "an integer >= 1", config.keep_last)
    _require(config.selfsup_start_fraction is None or 0 <= config.selfsup_start_fraction <= 1,
             "selfsup_start_fraction", "a number in [0, 1] or null", config.selfsup_start_fraction)
    _require(len(config.val_metrics) >= 1, "val_metrics", "at least one metric", list(config.val_metrics))
    for name, size in (("augment.geometric.crop_size", g.crop_size), ("augment.geometric.resize_to", g.resize_to)):
        _require(size is None or min(size) >= 1, name, "two integers >= 1 (H, W) or null", size)
    lo, hi = g.scale_range
    _require(0 < lo <= hi, "augment.geometric.scale_range", "0 < min <= max", list(g.scale_range))
    for key in ("prob_flip_lr", "prob_flip_ud"):
        _require(0 <= getattr(g, key) <= 1, f"augment.geometric.{key}", "a probability in [0, 1]", getattr(g, key))
    return dataclasses.replace(config, model=dataclasses.replace(config.model, options=_check_model_options(config)),
                               data=dataclasses.replace(config.data, synthetic=_check_synthetic(config)))


def resolve_derived(config: TrainConfig) -> TrainConfig:
    """``config`` with its derived values set: when ``selfsup_start_fraction`` is not None,
    ``loss.selfsup_start_step = round(selfsup_start_fraction * optim.steps)``.

    The fraction wins: a ``loss.selfsup_start_step`` given together with a fraction is replaced (set
    ``selfsup_start_fraction`` to null to choose the step itself). Idempotent, so it is applied wherever a
    configuration is settled: by :func:`parse_config`, by :func:`config_from_dict` and by the trainer (for a
    configuration built in code). A resumed run with another ``--steps`` resolves again with the new length:
    with a fraction, self-supervision then starts at that fraction of the new ``optim.steps``; without one, at
    the stored ``loss.selfsup_start_step``.
    """
    if config.selfsup_start_fraction is None:
        return config
    start = int(round(config.selfsup_start_fraction * config.optim.steps))
    return dataclasses.replace(config, loss=dataclasses.replace(config.loss, selfsup_start_step=start))


def dotted_items(data: dict | TrainConfig, prefix: str = "") -> dict:
    """The leaves of a configuration (or of its plain data) by dotted key: ``{"optim.lr": 0.0001, ...}``, the
    free-form sections included key by key (``model.options.channels``); tuples as lists."""
    if not isinstance(data, dict):
        data = data.to_dict()
    items = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else str(key)
        items.update(dotted_items(value, full) if isinstance(value, dict) else {full: value})
    return items


# ---------------------------------------------------------------------------------------------- sources
def config_from_dict(data: dict, base: TrainConfig | None = None) -> TrainConfig:
    """Build a :class:`TrainConfig` from plain data (as stored in checkpoints or YAML) merged on ``base`` (default
    :class:`TrainConfig`), checked (:func:`validate`) and with its derived values resolved (:func:`resolve_derived`).
    A key the data lacks keeps the base's value (a field added after a checkpoint was written: its default)."""
    return resolve_derived(validate(_merge(base or TrainConfig(), data)))


def _nested(key: str, value) -> dict:
    nested: dict = {}
    cursor = nested
    parts = key.strip().split(".")
    for part in parts[:-1]:
        cursor = cursor.setdefault(part, {})
    cursor[parts[-1]] = value
    return nested


def _override(item: str) -> tuple[str, object]:
    """The dotted key and typed value of one ``section.key=value`` override."""
    if "=" not in item:
        raise ConfigError(f"override {item!r}: expected section.key=value")
    key, raw = item.split("=", 1)
    if not raw.strip():  # "data.val=" is the empty string, not YAML's null
        return key.strip(), ""
    try:
        return key.strip(), yaml.safe_load(raw)
    except yaml.YAMLError as e:
        raise ConfigError(f"override {item!r}: value is not valid YAML ({e})") from e


def _read_yaml(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such configuration file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def _set_keys(data: dict, prefix: str = "") -> set[str]:
    """The dotted keys a YAML mapping sets: its leaves, an empty mapping counting as one."""
    keys = set()
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        keys |= _set_keys(v, key) if isinstance(v, dict) and v else {key}
    return keys


@dataclass(frozen=True)
class ParsedConfig:
    """What :func:`parse_config` returns.

    Attributes:
        config: the typed, validated configuration, derived values resolved (:func:`resolve_derived`).
        requested: the dotted keys the user set through the YAML file (its leaves, ``preset`` excepted), typed
            updates and ``key=value`` overrides, whatever their values (a resumed run reports those of them that
            differ from the stored configuration as ignored).
    """

    config: TrainConfig
    requested: frozenset[str]


def parse_config(preset_name: str | None = "synthetic", yaml_path: str | os.PathLike | None = None,
                 overrides: list[str] | None = None, updates: dict | None = None) -> ParsedConfig:
    """The one parse of a training configuration: preset, then YAML file, then typed updates, then overrides.

    Args:
        preset_name: the preset to start from (:data:`PRESETS`); None starts from :class:`TrainConfig`'s
            defaults. A YAML file's own ``preset:`` key takes its place.
        yaml_path: a YAML file of nested sections (``optim: {lr: 1e-4}``), or None.
        overrides: ``section.key=value`` strings, values parsed as YAML (``--set`` on the command line).
        updates: typed values by dotted key or as nested dicts (``{"optim.lr": 1e-5}``: the command line's own
            flags).

    Returns:
        a :class:`ParsedConfig`: the configuration, validated and with its derived values resolved
        (``loss.selfsup_start_step`` from ``selfsup_start_fraction``: the fraction wins; see
        :func:`resolve_derived`), and the keys the user set. Any mistake raises one :class:`ConfigError`.
    """
    data = {}
    if yaml_path is not None:
        data = _read_yaml(yaml_path)
        preset_name = data.pop("preset", preset_name)
    config = preset(preset_name) if preset_name else TrainConfig()
    requested = _set_keys(data) | set(updates or {})
    if data:
        config = _merge(config, data)
    for key, value in (updates or {}).items():
        config = _merge(config, _nested(key, value))
    for item in overrides or []:
        key, value = _override(item)
        requested.add(key)
        config = _merge(config, _nested(key, value))
    return ParsedConfig(resolve_derived(validate(config)), frozenset(requested))


def load_config(preset_name: str | None = "synthetic", yaml_path: str | os.PathLike | None = None,
                overrides: list[str] | None = None, updates: dict | None = None) -> TrainConfig:
    """``parse_config(...).config``: the configuration alone, for callers that need not know which keys the user
    set (see :func:`parse_config` for the arguments and the order they apply in)."""
    return parse_config(preset_name, yaml_path, overrides, updates).config

"""Training configuration: typed dataclasses, named presets, YAML files and ``key=value`` overrides.

One source of truth: a preset gives a complete :class:`TrainConfig`; a YAML file and then command-line
``--set section.key=value`` overrides are merged on top, each key checked against the dataclasses (an unknown
key is an error, not a silent no-op). The resolved configuration is stored, as plain data, in every
checkpoint.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import yaml

from .augment import GeometricConfig, PhotometricConfig
from .losses.objective import LossConfig

__all__ = ["ModelConfig", "DataConfig", "AugmentConfig", "OptimConfig", "TrainConfig", "PRESETS",
           "preset", "load_config", "apply_overrides", "config_from_dict", "ConfigError"]


class ConfigError(ValueError):
    """An unknown preset or key, or a value of the wrong type."""


@dataclass
class ModelConfig:
    """Network name in the registry (:func:`nccflow.models.build_model`) and its keyword options."""

    name: str = "pwc"
    options: dict = field(default_factory=dict)


@dataclass
class DataConfig:
    """Training and validation data as dataset spec strings (see :mod:`nccflow.data.spec`).

    Attributes:
        train, val: specs; ``val`` may be empty (no validation) and must have ground truth.
        synthetic: :class:`nccflow.data.SyntheticConfig` overrides for ``synthetic`` specs (e.g. size).
        workers: DataLoader workers per process.
        val_max_samples: cap on the validation pairs evaluated each time.
    """

    train: str = "synthetic:2000:0"
    val: str = "synthetic:64:1000"
    synthetic: dict = field(default_factory=dict)
    workers: int = 2
    val_max_samples: int = 64


@dataclass
class AugmentConfig:
    photometric: bool = True
    photometric_options: PhotometricConfig = field(default_factory=PhotometricConfig)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)


@dataclass
class OptimConfig:
    """Adam with a constant or exponentially decaying learning rate.

    ``schedule="exponential"`` halves the rate every ``decay_every`` steps, never below ``min_lr``; a linear
    warm-up of ``warmup_steps`` comes first. ``batch_size`` is per process: the effective batch under
    DistributedDataParallel is ``batch_size * world_size``.
    """

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    schedule: str = "constant"
    decay_every: int = 50_000
    min_lr: float = 1e-8
    warmup_steps: int = 0
    steps: int = 1000
    batch_size: int = 1
    grad_clip: float = 0.0


@dataclass
class TrainConfig:
    """Everything a training run needs. ``selfsup_start_fraction`` sets the step at which self-supervision
    starts (``loss.selfsup_start_step``) as a fraction of ``optim.steps`` (the paper: half of training);
    ``init_from`` names a checkpoint whose network weights start a new run (the optimiser starts fresh)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    selfsup_start_fraction: float = 0.5
    init_from: str = ""  # checkpoint whose weights start the run (e.g. FlyingChairs pre-training)
    out_dir: str = "runs/nccflow"
    seed: int = 0
    device: str = "auto"
    amp: bool = False  # mixed precision: float16 autocast on CUDA, bfloat16 on CPUs (AMX)
    log_every: int = 10
    val_every: int = 500
    checkpoint_every: int = 500
    keep_last: int = 3
    tensorboard: bool = True

    def to_dict(self) -> dict:
        return _plain(asdict(self))


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


# ---------------------------------------------------------------------------------------------- presets
# CPU-sized PWC-Net for the built-in data: a quarter of UFlow's decoder widths.
SMALL_PWC = {"channels": 16, "decoder_widths": [32, 32, 24, 16, 8], "refine_widths": [32, 32, 32, 24, 16, 8]}


def _chairs() -> TrainConfig:
    cfg = TrainConfig()
    cfg.data = DataConfig(train="chairs:data/FlyingChairs_release:train", val="chairs:data/FlyingChairs_release:val")
    cfg.augment.geometric = GeometricConfig(crop_size=(384, 512), prob_flip_lr=0.5)
    cfg.optim = OptimConfig(lr=1e-4, schedule="constant", steps=75_000, batch_size=1)
    cfg.loss = LossConfig(smooth=4.0, smooth_order=1, occlusion="wang")
    cfg.out_dir = "runs/chairs"
    return cfg


def _sintel() -> TrainConfig:
    cfg = TrainConfig()
    cfg.data = DataConfig(train="sintel:data/Sintel:training", val="sintel-clean:data/Sintel:training")
    cfg.augment.geometric = GeometricConfig(crop_size=(448, 1024), prob_flip_lr=0.5, prob_flip_ud=0.5)
    cfg.optim = OptimConfig(lr=1e-4, schedule="exponential", decay_every=20_000, steps=75_000, batch_size=1)
    cfg.loss = LossConfig(smooth=4.0, smooth_order=1, occlusion="wang")
    cfg.out_dir = "runs/sintel"
    return cfg


def _kitti() -> TrainConfig:
    cfg = TrainConfig()
    cfg.data = DataConfig(train="kitti-multiview:data/KITTI2015_multiview:training",
                          val="kitti2015:data/KITTI2015:training")
    cfg.augment.geometric = GeometricConfig(crop_size=(640, 640), prob_flip_lr=0.5)
    cfg.optim = OptimConfig(lr=1e-4, schedule="exponential", decay_every=20_000, steps=75_000, batch_size=1)
    cfg.loss = LossConfig(smooth=2.0, smooth_order=2, occlusion="brox")
    cfg.out_dir = "runs/kitti"
    return cfg


def _synthetic() -> TrainConfig:
    """The built-in data at a size where a CPU run is useful. Measured on a 2-core CPU with one thread per run and
    two runs side by side: 0.37 s per step before self-supervision starts (half of training), 0.67 s after."""
    cfg = TrainConfig()
    cfg.model = ModelConfig("pwc", dict(SMALL_PWC))
    cfg.data = DataConfig(train="synthetic:4000:0", val="synthetic:64:1000", synthetic={"size": [96, 128]},
                          workers=2, val_max_samples=64)
    cfg.augment.photometric = False
    cfg.augment.geometric = GeometricConfig(prob_flip_lr=0.0)
    cfg.optim = OptimConfig(lr=2e-4, schedule="constant", steps=3000, batch_size=4)
    cfg.loss = LossConfig(occlusion="wang", occlusion_after_steps=500, selfsup_crop=8)
    cfg.val_every = 250
    cfg.checkpoint_every = 500
    cfg.out_dir = "runs/synthetic"
    return cfg


PRESETS = {"chairs": _chairs, "sintel": _sintel, "kitti": _kitti, "synthetic": _synthetic}


def preset(name: str) -> TrainConfig:
    """A fresh :class:`TrainConfig` of a named preset (``chairs``, ``sintel``, ``kitti``, ``synthetic``)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; available: {', '.join(PRESETS)}")
    return PRESETS[name]()


# ---------------------------------------------------------------------------------------------- merging
def _coerce(value, target_type, key: str):
    """Convert a YAML value to the type of the dataclass field it replaces."""
    if target_type is None or value is None:
        return value
    if isinstance(target_type, type) and dataclasses.is_dataclass(target_type):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for {target_type.__name__}, got {value!r}")
        return _merge(target_type(), value, key)
    if isinstance(target_type, bool) or target_type is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if target_type is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if target_type is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if target_type is str and isinstance(value, str):
        return value
    if target_type in (tuple, list) and isinstance(value, (list, tuple)):
        return tuple(value) if target_type is tuple else list(value)
    if target_type is dict and isinstance(value, dict):
        return value
    raise ConfigError(f"{key}: expected {target_type.__name__}, got {value!r} ({type(value).__name__})")


def _field_type(instance, name):
    current = getattr(instance, name)
    if dataclasses.is_dataclass(current):
        return type(current)
    if current is None:
        return None
    return type(current)


def _merge(instance, updates: dict, prefix: str = ""):
    """Return a copy of dataclass ``instance`` with ``updates`` (nested dicts) applied, checking every key."""
    names = {f.name for f in dataclasses.fields(instance)}
    changes = {}
    for key, value in updates.items():
        full = f"{prefix}.{key}" if prefix else key
        if key not in names:
            raise ConfigError(f"unknown configuration key {full!r}; valid keys here: {', '.join(sorted(names))}")
        current = getattr(instance, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = _merge(current, value, full)
        else:
            changes[key] = _coerce(value, _field_type(instance, key), full)
    try:
        return dataclasses.replace(instance, **changes)
    except (ValueError, TypeError) as e:  # __post_init__ validation of a section
        raise ConfigError(f"{prefix or 'config'}: {e}") from e


def config_from_dict(data: dict, base: TrainConfig | None = None) -> TrainConfig:
    """Build a :class:`TrainConfig` from plain data (as stored in checkpoints or YAML)."""
    return _merge(base or TrainConfig(), data)


def apply_overrides(config: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply ``section.key=value`` strings; values are parsed as YAML (``1e-4``, ``[96, 128]``, ``true``)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as e:
            raise ConfigError(f"override {item!r}: value is not valid YAML ({e})") from e
        nested: dict = {}
        cursor = nested
        parts = key.strip().split(".")
        for part in parts[:-1]:
            cursor = cursor.setdefault(part, {})
        cursor[parts[-1]] = value
        config = _merge(config, nested)
    return config


def load_config(preset_name: str | None = "synthetic", yaml_path: str | os.PathLike | None = None,
                overrides: list[str] | None = None) -> TrainConfig:
    """Preset, then YAML file (which may name its own ``preset:``), then overrides."""
    data = {}
    if yaml_path is not None:
        path = Path(yaml_path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such configuration file")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML ({e})") from e
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        preset_name = data.pop("preset", preset_name)
    config = preset(preset_name) if preset_name else TrainConfig()
    if data:
        config = _merge(config, data)
    return apply_overrides(config, overrides or [])

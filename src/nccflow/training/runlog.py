"""A training run's records: ``metrics.jsonl`` (one JSON object per line), TensorBoard when installed, and the
progress bar; on rank 0 only."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from tqdm import tqdm

from ..core.outputs import write_atomic

__all__ = ["RunLog", "flat_record"]

log = logging.getLogger("nccflow.training.trainer")

class RunLog:
    """The run's records: ``metrics.jsonl`` (one JSON object per line), TensorBoard when installed, and the
    progress bar; everything on rank 0 only."""

    def __init__(self, out: Path, active: bool, tensorboard: bool, progress: bool, start: int, total: int) -> None:
        self.active = active
        self.path = out / "metrics.jsonl"
        self.history: list[dict] = []
        self.on_write = None  # called with the log's path after each write (the run folder's manifest follows it)
        self.writer = None
        if active and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(out / "tensorboard"))
            except ImportError:
                log.warning("tensorboard is not installed: no TensorBoard logs (pip install tensorboard); "
                            "metrics still go to %s", self.path)
        self.total, self.progress = total, progress
        self.bar = tqdm(total=total, initial=start, disable=not (progress and active), desc="train",
                        dynamic_ncols=True)

    def open_bar(self, start: int) -> None:
        """A new progress bar from ``start`` when the last one was closed (the next part of a run in parts)."""
        if getattr(self.bar, "_closed", False):
            self.bar = tqdm(total=self.total, initial=start, disable=not (self.progress and self.active),
                            desc="train", dynamic_ncols=True)

    def truncate(self, step: int) -> None:
        """Drop the records past ``step`` (the lost tail of an interrupted run) and a torn last line."""
        if not (self.active and self.path.exists()):
            return
        kept = []
        for number, line in enumerate(self.path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                log.warning("%s: line %d is not JSON (a write cut short?); dropped", self.path, number)
                continue
            if record.get("step", 0) <= step:
                kept.append(line)
        write_atomic(self.path, "".join(k + "\n" for k in kept))  # never a half-rewritten log
        if self.on_write is not None:
            self.on_write(self.path)

    def record(self, record: dict) -> None:
        if not self.active:
            return
        self.history.append(record)
        with open(self.path, "a") as f:  # an OSError (full disk) propagates: the trainer says what it means
            f.write(json.dumps(record) + "\n")
        if self.on_write is not None:
            self.on_write(self.path)
        if self.writer is not None:
            for key, value in flat_record(record).items():
                if key != "step" and isinstance(value, (int, float)):
                    self.writer.add_scalar(key if key.startswith("val/") else f"train/{key}", value, record["step"])

    def close(self) -> None:
        """Close the progress bar and the TensorBoard writer (metrics.jsonl is opened per record)."""
        self.bar.close()
        self.bar._closed = True
        if self.writer is not None:
            self.writer.close()


def flat_record(record: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in record.items():
        key = f"{prefix}/{k}" if prefix else k
        out.update(flat_record(v, key) if isinstance(v, dict) else {key: v})
    return out

"""The ``nccflow`` command line: train, eval, submit, infer, corpus, demo, export and synth.

Run ``nccflow COMMAND --help`` for the options of each command. Training options come from a preset, a YAML
file (``--config``), the typed flags and ``--set section.key=value`` overrides, in that order.

Every mistake of the user (a bad argument, a missing or malformed file, a folder in use, a full disk) is one
line on stderr naming the argument or file, and exit code 2; an internal error keeps its traceback. This module
imports nothing heavy at the top, so that ``nccflow --help`` and ``--version`` answer at once.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from ..core.io import FLOW_FORMATS
from ..core.precision import PRECISION_CHOICES
from ..core.version import __version__
from ..inference.settings import InferenceSettings  # the stages' flags are plain data: no torch for --help
from ..inference.shipped import DEFAULT_MODEL, SHIPPED_MODELS

log = logging.getLogger("nccflow")
EXPORT_FORMATS = ("onnx", "program", "torchscript")


class UsageError(Exception):
    """A command-line mistake found after parsing; the message names the argument."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (no usage dump), exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _integer(minimum: int, expected: str):
    """An argparse type: a whole number of at least ``minimum``, else one line saying what was ``expected``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
        return value

    return parse


_positive = _integer(1, "a positive integer")


def _positive_number(expected: str):
    """An argparse type: a finite number > 0, else one line saying what was ``expected``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not 0 < value < float("inf"):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse
_non_negative = _integer(0, "a whole number >= 0")


def _choices_list(allowed: tuple[str, ...]):
    """``a,b`` (or the flag repeated) -> a list of names from ``allowed``."""

    def parse(text: str) -> list[str]:
        names = [t.strip() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in allowed]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"expected names from {', '.join(allowed)} separated by commas, "
                                             f"got {text!r}")
        return names

    return parse


class _Renamed(argparse.Action):
    """An option's earlier spelling: still accepted, with a one-line note naming the current one."""

    def __init__(self, *args, current: str, append: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.current, self.append = current, append

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"nccflow: note: {option_string} is now {self.current}", file=sys.stderr)
        if self.nargs == 0:  # a flag: it stands for a value of the current option
            values = self.const
        if self.append:
            values = [*(getattr(namespace, self.dest) or []), values]
        setattr(namespace, self.dest, values)


def _alias(p, old: str, dest: str, append: bool = False) -> None:
    p.add_argument(old, dest=dest, action=_Renamed, current="--" + dest.replace("_", "-"), append=append,
                   help=argparse.SUPPRESS)


def _dis_aliases(p) -> None:
    """``--dis`` / ``--no-dis``, earlier spellings of ``--classical dis`` / ``--classical none``."""
    for old, value in (("--dis", ("dis",)), ("--no-dis", ())):
        p.add_argument(old, dest="classical", action=_Renamed, nargs=0, const=value, default=argparse.SUPPRESS,
                       current=f"--classical {','.join(value) or 'none'}", help=argparse.SUPPRESS)


def inference_flags(p) -> None:
    """The inference flags of every command that infers (``infer``, ``eval``, ``submit``, ``corpus``): one per
    option of :meth:`nccflow.inference.settings.InferenceSettings.flags`, each absent from the parsed arguments
    unless given, so that the model's recommendation stands for the others (:func:`inference_options`)."""
    default = SHIPPED_MODELS[DEFAULT_MODEL].inference
    for flag in InferenceSettings.flags():
        text = flag.help
        if flag.recommended:
            value = default.get(flag.option, False if flag.parse is None else None)  # an option left out is off
            text += f" (default: the model's setting; {DEFAULT_MODEL}'s: {_said(value)})"
        if flag.parse is None and flag.choices is None:
            p.add_argument(flag.name, dest=flag.option, action=argparse.BooleanOptionalAction,
                           default=argparse.SUPPRESS, help=text)
        else:
            p.add_argument(flag.name, dest=flag.option, type=flag.parse, choices=flag.choices, metavar=flag.metavar,
                           default=argparse.SUPPRESS, help=text)
    _dis_aliases(p)


def _said(value) -> str:
    """A recommended setting as its flag takes it: ``on`` / ``off``, ``none``, comma-separated values."""
    if isinstance(value, bool) or value is None:
        return {True: "on", False: "off", None: "none"}[value]
    if isinstance(value, (list, tuple)):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value) or "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def inference_options(args) -> dict:
    """The inference options given on the command line, by the keyword of :func:`nccflow.load_estimator` (the
    estimator's options, ``pipeline``, ``resolution``)."""
    return {f.option: getattr(args, f.option) for f in InferenceSettings.flags() if hasattr(args, f.option)}


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _device(args):
    from ..core.devices import device_from_name

    try:
        return device_from_name(args.device or "auto")
    except ValueError as e:
        raise UsageError(f"argument --device: {e}") from None


def _estimator(args):
    from ..inference.estimator import load_estimator

    return load_estimator(args.checkpoint, device=_device(args), precision=args.precision, **inference_options(args))


def _flatten(lists) -> list[str]:
    out: list[str] = []
    for names in lists or []:
        out += [n for n in names if n not in out]
    return out


# -------------------------------------------------------------------------------------------- commands
# Typed training flags and the configuration keys they set (argparse has already converted their values).
TRAIN_FLAGS = (("steps", "optim.steps"), ("batch_size", "optim.batch_size"), ("lr", "optim.lr"), ("out", "out_dir"),
               ("data", "data.train"), ("val_data", "data.val"), ("device", "device"), ("seed", "seed"))


def cmd_train(args) -> int:
    from ..training.config import parse_config
    from ..training.trainer import train

    updates = {key: getattr(args, flag) for flag, key in TRAIN_FLAGS if getattr(args, flag) is not None}
    parsed = parse_config(args.preset, args.config, list(args.set or []), updates=updates)
    result = train(parsed.config, resume=args.resume if args.resume in (False, True) else Path(args.resume),
                   progress=not args.no_progress,
                   overwrite=("delete" if args.delete_old else "move") if args.overwrite else None,
                   requested=parsed.requested)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun only rank 0 reports
        best = "; ".join(f"best {k} {v['value']:.3f}: {v['path']}" for k, v in result.best.items()
                         if v["value"] is not None) or "no validation"
        print(f"{'interrupted' if result.interrupted else 'finished'} at step {result.step}; "
              f"last checkpoint: {result.last_checkpoint}; {best}")
    return 130 if result.interrupted else 0


def cmd_eval(args) -> int:
    from ..core.outputs import OutputFolder
    from ..data import from_spec
    from ..evaluation.evaluate import evaluate, format_table, write_results

    out = Path(args.out)
    OutputFolder(out, args.overwrite).claim(["results.json", "results.csv"])  # refuse before any work
    flow_dirs = _flow_folders(args.data)
    estimator = _estimator(args)
    results = {}
    for spec in args.data:
        dataset = from_spec(spec)
        if getattr(dataset, "report", None):
            r = dataset.report
            print(f"{spec}: {len(dataset)} of {r['pairs']} pairs ({r['across_cut']} across {r['cuts']} scene cut(s), "
                  f"{r['static']} static dropped); picture rows {r['box'][0]}-{r['box'][1]}, columns "
                  f"{r['box'][2]}-{r['box'][3]}")
        flow_dir = Path(args.write_flow) / flow_dirs[spec] if args.write_flow else None
        results[spec] = evaluate(estimator, dataset, max_samples=args.max_samples, write_flow_dir=flow_dir,
                                 progress=not args.no_progress, overwrite=args.overwrite)
        if getattr(dataset, "gt_folders", "") and "+" not in dataset.gt_folders:
            print(f"{spec}: only {dataset.gt_folders}/ exists; all figures use it alone")
    print(format_table(results))
    write_results(results, out / "results.json", out / "results.csv", overwrite=True)
    print(f"wrote {out / 'results.json'} and {out / 'results.csv'}")
    return 0


def _flow_folders(specs: list[str]) -> dict[str, str]:
    """One ``--write-flow`` subfolder per dataset spec: its kind (``sintel``), with the last part of its path
    when the kind repeats (``frames-clipA``), numbered when that repeats too; never two specs in one folder."""
    kinds = [s.split(":")[0] for s in specs]
    names = {}
    for spec, kind in zip(specs, kinds):
        name = kind
        if kinds.count(kind) > 1:
            parts = [p for p in spec.split(":")[1:] if p]
            tail = Path(parts[0]).name if parts else ""
            name = f"{kind}-{tail}" if tail else kind
        base, n = name, 1
        while name in names.values():
            n += 1
            name = f"{base}-{n}"
        names[spec] = name
    return names


def cmd_submit(args) -> int:
    from ..evaluation.evaluate import inference_label, write_kitti_submission, write_sintel_submission

    estimator = _estimator(args)
    if args.benchmark == "sintel":
        path = write_sintel_submission(estimator, args.data, args.out, progress=not args.no_progress,
                                       overwrite=args.overwrite)
    else:
        path = write_kitti_submission(estimator, args.data, args.out, 2015 if args.benchmark == "kitti2015" else 2012,
                                      progress=not args.no_progress, overwrite=args.overwrite)
    print(f"wrote the {args.benchmark} submission to {path} ({inference_label(estimator.settings)})")
    return 0


def _infer_dataset(inputs: list[Path], stride: int):
    from ..data import FrameFolder, Video
    from ..data.footage import IMAGE_SUFFIXES
    from ..inference.infer import TwoImages

    for p in inputs:
        if not p.exists():
            raise UsageError(f"{p}: no such image, folder or video")
    if len(inputs) == 2 and all(p.is_file() for p in inputs):
        return TwoImages(*inputs)
    if len(inputs) == 2:
        odd = next(p for p in inputs if not p.is_file())
        what = "a folder" if odd.is_dir() else "not a regular file (a pipe, a device, ...)"
        raise UsageError(f"{odd}: is {what}, not an image; infer takes two images (IMG1 IMG2), one folder of frames "
                         "or one video file")
    if len(inputs) == 1 and inputs[0].is_dir():
        return FrameFolder(inputs[0], stride)
    if len(inputs) == 1 and inputs[0].suffix.lower() in IMAGE_SUFFIXES:
        raise UsageError(f"{inputs[0]}: one image has no flow; give two images (IMG1 IMG2), a folder of frames or "
                         "a video")
    if len(inputs) == 1:
        return Video(inputs[0], stride)
    raise UsageError(f"infer takes two images, one folder of frames or one video file, got {len(inputs)} paths")


def cmd_infer(args) -> int:
    from ..inference.infer import check_outputs, infer_dataset

    dataset = _infer_dataset([Path(p) for p in args.inputs], args.stride)
    formats = _flatten(args.format) or ["flo", "color"]
    estimator = _estimator(args)  # a checkpoint that does not load is refused before the output folder is made
    try:  # existing outputs are refused before the model is adapted
        check_outputs(dataset, args.out, formats, args.occlusion, args.overwrite)
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.adapt or args.adapt_steps:
        estimator = estimator.adapt(dataset, steps=args.adapt_steps, progress=not args.no_progress)
        a = estimator.adapted
        verdict = ("kept: it" if a["kept"] else "not kept (the unadapted model is used): it did not") + \
            f" lower the census error on {a['held_out']} held-out pair(s), {a['before']['census']:.3f} -> " \
            f"{a['after']['census']:.3f}"
        print(f"adapted on {a['pairs']} pair(s) for {a['steps']} steps at {a['network_size'][0]}x"
              f"{a['network_size'][1]}: objective {a['objective_first']:.3f} -> {a['objective_last']:.3f}; {verdict}")
    written = infer_dataset(estimator, dataset, args.out, formats=formats,
                            occlusion=args.occlusion, batch_size=args.batch_size, overwrite=args.overwrite,
                            progress=not args.no_progress)
    print(f"wrote {len(written)} files to {args.out}")
    return 0


def cmd_corpus(args) -> int:
    from ..inference.corpus_run import run_corpus

    formats = _flatten(args.format)
    if "none" in formats and len(formats) > 1:
        others = ", ".join(f for f in formats if f != "none")
        raise UsageError(f"argument --format: 'none' cannot be combined with {others}")
    if args.max_frames is not None and args.max_frames < args.stride + 1:
        raise UsageError(f"argument --max-frames: {args.max_frames} frame(s) make no pair at --stride {args.stride}")
    summary = run_corpus(args.corpus, args.out, checkpoint=args.checkpoint, formats=[f for f in formats if f != "none"],
                         occlusion=args.occlusion, label_free=not args.no_label_free, stride=args.stride,
                         max_frames=args.max_frames, batch_size=args.batch_size,
                         device=args.device if args.ray else _device(args),  # on Ray: the workers' devices
                         precision=args.precision, inference=inference_options(args), verify=args.verify,
                         retry_errors=args.retry_errors, overwrite=args.overwrite, progress=not args.no_progress,
                         ray=args.ray, actors=args.actors)
    rate = f" ({summary.pairs / summary.seconds:.2f} pairs/s)" if summary.pairs else ""
    print(f"{summary.items} clip(s): {summary.done} done now, {summary.skipped} finished earlier, {summary.errors} "
          f"with errors; {summary.pairs} pair(s) in {summary.seconds:.1f} s{rate}")
    for row in summary.error_rows[:5]:
        print(f"  error: {row['path']}: {row['error']}")
    if len(summary.error_rows) > 5:
        print(f"  ... {len(summary.error_rows) - 5} more (column 'error' of the table)")
    print("table: " + ", ".join(str(p) for p in summary.tables))
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    report = run_demo(args.out, steps=args.steps, test_pairs=args.test_pairs, progress=not args.no_progress,
                      overwrite=args.overwrite, minutes=args.minutes)
    print(report.read_text())
    print(f"report: {report}\npanels: {report.parent / 'panels'}")
    return 0


def cmd_export(args) -> int:
    import importlib.util

    from ..core.outputs import OutputFolder
    from ..inference.export import check_export_size, export_onnx, export_program, export_torchscript, onnx_opsets
    from ..models.checkpoint import load_checkpoint, model_from_checkpoint, resolve_checkpoint

    size = tuple(args.size)
    if min(size) < 1:
        raise UsageError(f"argument --size: expected two positive integers (H W), got {list(size)}")
    formats = _flatten(args.format) or ["onnx", "program"]
    suffixes = {"onnx": ".onnx", "program": ".pt2", "torchscript": ".ts"}
    skipped = []
    if "onnx" in formats and importlib.util.find_spec("onnx") is None:
        formats.remove("onnx")
        skipped.append("onnx: skipped (the onnx package is not installed: pip install 'nccflow[export]')")
    if "onnx" in formats and args.opset not in onnx_opsets():
        opsets = onnx_opsets()
        raise UsageError(f"argument --opset: expected {opsets.start} (grid_sample) to {opsets.stop - 1} (the newest "
                         f"this torch exports), got {args.opset}")
    if not args.out.strip():
        raise UsageError("argument --out: an empty path; give the output path without extension (e.g. out/model)")
    out = Path(args.out)
    if args.out.endswith(("/", os.sep)) or out.is_dir():  # a folder: the files go inside it, named model.*
        out = out / "model"
    sidecars = [".onnx.data"] if "onnx" in formats else []  # external weights the ONNX exporter may write
    folder = OutputFolder(out.parent, args.overwrite, command="export", source=out.name)
    with folder:
        targets = folder.claim([out.name + suffixes[f] for f in formats] + [out.name + s for s in sidecars])
        path = resolve_checkpoint(args.checkpoint)
        model = model_from_checkpoint(load_checkpoint(path), path).to(_device(args))
        try:
            check_export_size(model, size)
        except ValueError as e:
            raise UsageError(f"argument --size: {e}") from None
        writers = {"onnx": lambda p: export_onnx(model, p, size, args.opset, folder=folder),
                   "program": lambda p: export_program(model, p, size, folder=folder),
                   "torchscript": lambda p: export_torchscript(model, p, size, folder=folder)}
        for fmt, target in zip(formats, targets):
            res = writers[fmt](target)
            diff = res["max_abs_diff"]
            via = f", {res['exporter']}" if "exporter" in res else ""
            print(f"{fmt}: {res['path']} (max abs difference to PyTorch on {res['device']}, random pair: "
                  f"{'onnxruntime not installed' if diff is None else f'{diff:.3g} px'}{via})")
    for line in skipped:
        print(line)
    return 0


def cmd_synth(args) -> int:
    from ..data import SyntheticFlow, export_chairs_layout

    ds = SyntheticFlow(args.num, seed=args.seed, size=tuple(args.size))
    root = export_chairs_layout(ds, args.out, overwrite=args.overwrite, progress=not args.no_progress)
    print(f"wrote {args.num} pairs in the FlyingChairs layout to {root} (read them with 'chairs:{root}:train')")
    return 0


# -------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nccflow", description="Unsupervised optical flow with the NccFlow losses.")
    parser.add_argument("--version", action="version", version=f"nccflow {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(p, checkpoint=True, overwrite="replace existing outputs", precision=True, device=None):
        if checkpoint:
            p.add_argument("--checkpoint", default=DEFAULT_MODEL,
                           help="nccflow checkpoint file, or a shipped model's name: " + "; ".join(
                               f"{m.name}: {m.summary}" for m in SHIPPED_MODELS.values()) +
                           f" (default: {DEFAULT_MODEL})")
        if checkpoint if device is None else device:
            p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 or mps (default: CUDA when available)")
        if checkpoint and precision == "benchmark":
            # benchmark figures are float32 unless asked, as the trainer validates (docs/recipes.md)
            p.add_argument("--precision", choices=PRECISION_CHOICES, default="float32",
                           help="float32 (default: the reference, as the trainer validates, so that the figures "
                                "compare with the paper's and with the run's validation), auto (bfloat16 where the "
                                "device runs it in hardware, else float32) or bfloat16; the tables and results.json "
                                "say which")
        elif checkpoint and precision:
            p.add_argument("--precision", choices=PRECISION_CHOICES, default="auto",
                           help="auto (default: bfloat16 where the device runs it in hardware, else float32), float32 "
                                "(the reference) or bfloat16 (its speed and accuracy: docs/performance.md)")
        if overwrite:
            p.add_argument("--overwrite", action="store_true", help=overwrite)
        p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("train", help="train a model without ground truth")
    p.add_argument("--preset", default="synthetic", help="chairs, sintel, kitti, footage (your own clips: --train-data "
                                                          "video:a.mp4+frames:b/) or synthetic (default)")
    p.add_argument("--config", help="YAML file with configuration overrides (may name its own preset)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override, e.g. --set loss.smooth=2")
    p.add_argument("--steps", type=_positive)
    p.add_argument("--batch-size", type=_positive)
    p.add_argument("--lr", type=float)
    p.add_argument("--out", help="run folder (checkpoints, metrics.jsonl, config.json, tensorboard)")
    p.add_argument("--data", help="training dataset spec, e.g. chairs:/data/FlyingChairs_release:train (+ joins "
                                   "several)")
    _alias(p, "--train-data", "data")
    p.add_argument("--val-data", help="validation dataset spec with ground truth ('' for none)")
    p.add_argument("--seed", type=_non_negative)
    p.add_argument("--resume", nargs="?", const=True, default=False,
                   help="resume from the latest readable checkpoint of the run folder, or from the given file; "
                        "the run continues with the configuration stored in the checkpoint (only --steps may change)")
    common(p, checkpoint=False, device=True,
           overwrite="start a new run in a folder that holds another run: the old run's files are moved aside to "
                     "FOLDER.old-TIME (or deleted with --delete-old)")
    p.add_argument("--delete-old", action="store_true", help="with --overwrite, delete the old run's files instead "
                                                             "of moving them aside")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a checkpoint on datasets with ground truth, or label-free on footage")
    p.add_argument("--data", action="append",
                   help="dataset spec (required); repeat for several (video:/frames: specs, without ground truth, get "
                        "the label-free figures)")
    _alias(p, "--dataset", "data", append=True)
    p.add_argument("--max-samples", type=_positive)
    p.add_argument("--write-flow", help="also save every prediction under this folder")
    p.add_argument("--out", default="eval", help="folder for results.json and results.csv")
    common(p, precision="benchmark")
    inference_flags(p)
    p.set_defaults(func=cmd_eval, requires=("data",))

    p = sub.add_parser("submit", help="write Sintel / KITTI test-server submissions")
    p.add_argument("benchmark", choices=["sintel", "kitti2015", "kitti2012"])
    p.add_argument("--data", help="the benchmark's root folder, holding test/ (Sintel) or testing/ (KITTI) "
                                   "(required)")
    _alias(p, "--root", "data")
    p.add_argument("--out", required=True)
    common(p, precision="benchmark")
    inference_flags(p)
    p.set_defaults(func=cmd_submit, requires=("data",))

    p = sub.add_parser("infer", help="flow of two images, a folder of frames or a video")
    p.add_argument("inputs", nargs="+", help="IMG1 IMG2 | FOLDER | VIDEO")
    p.add_argument("--out", required=True)
    p.add_argument("--format", action="append", type=_choices_list(FLOW_FORMATS), metavar="F[,F...]",
                   help=f"outputs among {', '.join(FLOW_FORMATS)}, comma-separated or repeated (default: flo,color)")
    p.add_argument("--occlusion", action="store_true", help="also write forward-backward visibility masks")
    p.add_argument("--stride", type=_positive, default=1, help="frame stride for folders and videos")
    p.add_argument("--batch-size", type=_positive, default=4)
    p.add_argument("--adapt", action="store_true",
                   help="first fine-tune a copy of the model on the clip without ground truth, kept only if it "
                        "explains held-out pairs of the clip better; the checkpoint is not changed")
    p.add_argument("--adapt-steps", type=_positive, metavar="STEPS",
                   help="adaptation steps (implies --adapt; default: nccflow.inference.adapt.AdaptConfig.steps; "
                        "benchmarks/adapt.txt times them)")
    common(p)
    inference_flags(p)
    p.set_defaults(func=cmd_infer)

    p = sub.add_parser("corpus", help="flow and motion statistics over many videos: one table, resumable, "
                                      "optionally on Ray")
    p.add_argument("corpus", help="a folder of videos (and frame folders), a glob ('clips/**/*.mp4', quoted) or a "
                                  "manifest (.txt: one path per line; .csv: a 'path' column, optionally 'id')")
    p.add_argument("--out", required=True, help="output folder: results.csv/.parquet, items/<id>/ (rerun to resume)")
    p.add_argument("--format", action="append", type=_choices_list(FLOW_FORMATS + ("none",)), metavar="F[,F...]",
                   help=f"per-pair outputs among {', '.join(FLOW_FORMATS)}, or none (default: none, the table only)")
    p.add_argument("--occlusion", action="store_true", help="also write forward-backward visibility masks")
    p.add_argument("--no-label-free", action="store_true",
                   help="skip the label-free figures (census, photo, fb, occluded, ...): forward flow only, about "
                        "half the time")
    p.add_argument("--stride", type=_positive, default=1, help="pair frame t with t + STRIDE")
    p.add_argument("--max-frames", type=_positive, help="read at most this many frames of each clip")
    p.add_argument("--batch-size", type=_positive, default=4)
    p.add_argument("--verify", action="store_true", help="on resume, check every output's sha256, not only its size")
    p.add_argument("--retry-errors", action=argparse.BooleanOptionalAction, default=True,
                   help="redo clips that failed on an earlier run (default; --no-retry-errors keeps their error rows "
                        "unless the clip's file changed)")
    p.add_argument("--ray", nargs="?", const=True, default=None, metavar="ADDRESS",
                   help="run on Ray Data (pip install 'nccflow[ray]'): a local instance, or the cluster at ADDRESS "
                        "(the output folder must be on storage every node sees; give --ray after CORPUS, or as "
                        "--ray=ADDRESS)")
    p.add_argument("--actors", type=_positive, help="Ray actors (default: one per GPU, else one per CPU)")
    common(p, overwrite="redo an output folder that holds a corpus run with other settings")
    inference_flags(p)
    p.set_defaults(func=cmd_corpus, finish="run it again to finish: the clips done are kept")

    p = sub.add_parser("demo", help="train on built-in synthetic data and report (its length is estimated up front; "
                                    "--minutes or --steps shorten it)")
    p.add_argument("--out", default="nccflow-demo")
    p.add_argument("--steps", type=_positive, default=1200, help="training steps (default 1200; fewer train less)")
    p.add_argument("--minutes", type=_positive_number("a positive number of minutes"), metavar="M",
                   help="stop training after about M minutes (at the step reached; the report says how many)")
    p.add_argument("--test-pairs", type=_positive, default=64)
    common(p, checkpoint=False, overwrite="replace an earlier demo in --out (its run is moved aside)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("export", help="export a checkpoint to ONNX, torch.export and/or TorchScript")
    p.add_argument("--out", required=True, help="output path without extension")
    p.add_argument("--format", action="append", type=_choices_list(EXPORT_FORMATS), metavar="F[,F...]",
                   help="onnx (.onnx), program (torch.export, .pt2), torchscript (.ts, deprecated by torch); "
                        "comma-separated or repeated (default: onnx,program)")
    p.add_argument("--size", type=int, nargs=2, default=[384, 512], metavar=("H", "W"))
    p.add_argument("--opset", type=int, default=18)
    common(p, overwrite="replace existing exported files", precision=False)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("synth", help="write synthetic pairs to disk in the FlyingChairs layout")
    p.add_argument("--out", required=True)
    p.add_argument("--num", type=_positive, default=100)
    p.add_argument("--seed", type=_non_negative, default=0)
    p.add_argument("--size", type=_positive, nargs=2, default=[384, 512], metavar=("H", "W"))
    common(p, checkpoint=False, overwrite="replace an earlier export (pairs it no longer has are removed)")
    p.set_defaults(func=cmd_synth)
    return parser


def _user_errors() -> tuple[type[BaseException], ...]:
    """The exceptions that are the user's or the environment's, shown as one line (imported lazily)."""
    from ..core.io import FlowFormatError
    from ..core.outputs import OutputFolderError
    from ..data import DatasetLayoutError, DatasetSpecError, MissingDependencyError
    from ..inference.infer import MemoryLimitError
    from ..models.checkpoint import CheckpointError
    from ..training.config import ConfigError
    from ..training.runfolder import RunFolderError
    from ..training.trainer import TrainingError

    return (UsageError, CheckpointError, ConfigError, DatasetLayoutError, DatasetSpecError, MissingDependencyError,
            FlowFormatError, RunFolderError, TrainingError, OSError, OutputFolderError, MemoryLimitError)


def _describe(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename and not isinstance(e, (FileExistsError,)) and e.strerror:
        return f"{e.filename}: {e.strerror}"
    return str(e)


class Interrupted(KeyboardInterrupt):
    """SIGTERM (what ``kill`` and schedulers send first), raised where the command stands, as Ctrl-C is: every
    ``with`` block unwinds (the output folder's lock is released, no partial file is left under its name)."""

    def __init__(self, signum: int) -> None:
        super().__init__("SIGTERM" if signum == signal.SIGTERM else f"signal {signum}")
        self.signum = signum


@contextlib.contextmanager
def _signals_as_interrupt():
    """SIGTERM raises :class:`Interrupted` in the main thread while a command runs (training's own handler nests
    inside it); the previous handler is restored after. Yields the list of signals received."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def interrupt(signum, frame):
        received.append(signum)
        raise Interrupted(signum)

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield received
    finally:
        signal.signal(signal.SIGTERM, previous)


def _check_environment() -> None:
    """The environment variables nccflow reads, checked before any work (one line naming the variable)."""
    from ..core.io import max_pixels

    try:
        max_pixels()
    except ValueError as e:
        raise UsageError(f"environment variable {e}") from None


def main(argv: list[str] | None = None) -> int:
    """Run the ``nccflow`` command line with ``argv`` (default ``sys.argv[1:]``); returns the exit code: 0, 2 for
    a mistake of the user's (one line on stderr), 130 after Ctrl-C and 143 after SIGTERM (the command stopped
    where it stood, its output folder released)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in getattr(args, "requires", ()):
        if not getattr(args, name):
            parser.error(f"{args.command}: the argument --{name} is required")
    _setup_logging(args.verbose)
    received: list[int] = []
    try:
        with _signals_as_interrupt() as received:
            _check_environment()
            return args.func(args)
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", None) or (received[-1] if received else signal.SIGINT)
        # how a rerun finishes: a command that resumes says so itself; one that refuses to replace its outputs
        # needs --overwrite (which keeps aside any file nccflow did not write)
        again = getattr(args, "finish", None) or (
            "run it again with --overwrite to finish: it replaces only the files nccflow wrote there"
            if hasattr(args, "overwrite") else "run it again to finish")
        what = str(e) if str(e) and str(e) != "SIGTERM" else ("stopped before finishing: the files written so far "
                                                             f"are whole, the rest are missing ({again})")
        print(f"nccflow {args.command}: interrupted ({'SIGTERM' if signum == signal.SIGTERM else 'Ctrl-C'}): {what}",
              file=sys.stderr)
        return 128 + signum
    except Exception as e:
        if not isinstance(e, _user_errors()):
            raise  # an internal error: keep its traceback
        print(f"nccflow {args.command}: error: {_describe(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""The ``nccflow`` command line: train, eval, infer, demo, export and synth.

Run ``nccflow COMMAND --help`` for the options of each command. Training options come from a preset, a YAML
file (``--config``) and ``--set section.key=value`` overrides, in that order.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from . import __version__

log = logging.getLogger("nccflow")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _estimator(args):
    from .estimator import load_estimator

    return load_estimator(args.checkpoint, device=args.device, resolution=getattr(args, "resolution", "train"))


# -------------------------------------------------------------------------------------------- commands
# Typed training flags and the configuration keys they set (argparse has already converted their values).
TRAIN_FLAGS = (("steps", "optim.steps"), ("batch_size", "optim.batch_size"), ("lr", "optim.lr"), ("out", "out_dir"),
               ("train_data", "data.train"), ("val_data", "data.val"), ("device", "device"), ("seed", "seed"))


def cmd_train(args) -> int:
    from .config import load_config
    from .train import train

    updates = {key: getattr(args, flag) for flag, key in TRAIN_FLAGS if getattr(args, flag) is not None}
    config = load_config(args.preset, args.config, list(args.set or []), updates=updates)
    result = train(config, resume=args.resume if args.resume in (False, True) else Path(args.resume),
                   progress=not args.no_progress)
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun only rank 0 reports
        best = "; ".join(f"best {k} {v['value']:.3f}: {v['path']}" for k, v in result.best.items()
                         if v["value"] is not None) or "no validation"
        print(f"{'interrupted' if result.interrupted else 'finished'} at step {result.step}; "
              f"last checkpoint: {result.last_checkpoint}; {best}")
    return 130 if result.interrupted else 0


def cmd_eval(args) -> int:
    from .data import from_spec
    from .evaluate import evaluate, format_table, write_results

    estimator = _estimator(args)
    results = {}
    for spec in args.dataset:
        dataset = from_spec(spec)
        flow_dir = Path(args.write_flow) / spec.split(":")[0] if args.write_flow else None
        results[spec] = evaluate(estimator, dataset, max_samples=args.max_samples, write_flow_dir=flow_dir,
                                 progress=not args.no_progress)
        if getattr(dataset, "ground_truth", "") and "+" not in dataset.ground_truth:
            print(f"{spec}: only {dataset.ground_truth}/ exists; all figures use it alone")
    print(format_table(results))
    out = Path(args.out)
    write_results(results, out / "results.json", out / "results.csv")
    print(f"wrote {out / 'results.json'} and {out / 'results.csv'}")
    return 0


def cmd_submit(args) -> int:
    from .evaluate import write_kitti_submission, write_sintel_submission

    estimator = _estimator(args)
    if args.benchmark == "sintel":
        path = write_sintel_submission(estimator, args.root, args.out, progress=not args.no_progress)
    else:
        path = write_kitti_submission(estimator, args.root, args.out, 2015 if args.benchmark == "kitti2015" else 2012,
                                      progress=not args.no_progress)
    print(f"wrote the {args.benchmark} submission to {path}")
    return 0


def cmd_infer(args) -> int:
    from .data import FrameFolder, Video
    from .infer import TwoImages, infer_dataset

    inputs = [Path(p) for p in args.inputs]
    for p in inputs:
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such image, folder or video")
    if len(inputs) == 2 and all(p.is_file() for p in inputs):
        dataset = TwoImages(*inputs)
    elif len(inputs) == 1 and inputs[0].is_dir():
        dataset = FrameFolder(inputs[0], args.stride)
    elif len(inputs) == 1 and inputs[0].is_file():
        dataset = Video(inputs[0], args.stride)
    else:
        raise ValueError("infer takes two images, one folder of frames, or one video file")
    estimator = _estimator(args)
    written = infer_dataset(estimator, dataset, args.out, formats=args.format, occlusion=args.occlusion,
                            batch_size=args.batch_size, overwrite=args.overwrite, progress=not args.no_progress)
    print(f"wrote {len(written)} files to {args.out}")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    report = run_demo(args.out, steps=args.steps, test_pairs=args.test_pairs, progress=not args.no_progress)
    print(report.read_text())
    print(f"report: {report}\npanels: {report.parent / 'panels'}")
    return 0


def cmd_export(args) -> int:
    from .checkpoint import load_checkpoint, model_from_checkpoint
    from .distributed import device_from_name
    from .estimator import SHIPPED_MODELS
    from .export import export_onnx, export_program, export_torchscript

    path = SHIPPED_MODELS.get(args.checkpoint, args.checkpoint)
    model = model_from_checkpoint(load_checkpoint(path), path).to(device_from_name(args.device or "auto"))
    size = tuple(args.size)
    out = Path(args.out)
    writers = {"onnx": (".onnx", lambda p: export_onnx(model, p, size, args.opset)),
               "program": (".pt2", lambda p: export_program(model, p, size)),
               "torchscript": (".ts", lambda p: export_torchscript(model, p, size))}
    for fmt in args.format:
        suffix, write = writers[fmt]
        res = write(out.with_suffix(suffix))
        diff = res["max_abs_diff"]
        via = f", {res['exporter']}" if "exporter" in res else ""
        print(f"{fmt}: {res['path']} (max abs difference to PyTorch on {res['device']}, random pair: "
              f"{'onnxruntime not installed' if diff is None else f'{diff:.3g} px'}{via})")
    return 0


def cmd_synth(args) -> int:
    from .data import SyntheticFlow, export_chairs_layout

    ds = SyntheticFlow(args.num, seed=args.seed, size=tuple(args.size))
    root = export_chairs_layout(ds, args.out, overwrite=args.overwrite, progress=not args.no_progress)
    print(f"wrote {args.num} pairs in the FlyingChairs layout to {root} (read them with 'chairs:{root}:train')")
    return 0


# -------------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nccflow", description="Unsupervised optical flow with the NccFlow losses.")
    parser.add_argument("--version", action="version", version=f"nccflow {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p, checkpoint=True):
        if checkpoint:
            p.add_argument("--checkpoint", required=True, help="nccflow checkpoint file, or 'synthetic-cpu'")
            p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: CUDA when available)")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser("train", help="train a model without ground truth")
    p.add_argument("--preset", default="synthetic", help="chairs, sintel, kitti or synthetic (default)")
    p.add_argument("--config", help="YAML file with configuration overrides (may name its own preset)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override, e.g. --set loss.smooth=2")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--out", help="run folder (checkpoints, metrics.jsonl, tensorboard)")
    p.add_argument("--train-data", help="dataset spec, e.g. chairs:/data/FlyingChairs_release:train")
    p.add_argument("--val-data", help="dataset spec with ground truth ('' for none)")
    p.add_argument("--device")
    p.add_argument("--seed", type=int)
    p.add_argument("--resume", nargs="?", const=True, default=False,
                   help="resume from the latest checkpoint of the run folder, or from the given file; the run "
                        "continues with the configuration stored in the checkpoint (only --steps may change)")
    common(p, checkpoint=False)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a checkpoint on datasets with ground truth")
    p.add_argument("--dataset", action="append", required=True, help="dataset spec; repeat for several")
    p.add_argument("--max-samples", type=int)
    p.add_argument("--write-flow", help="also save every prediction under this folder")
    p.add_argument("--out", default="eval", help="folder for results.json and results.csv")
    p.add_argument("--resolution", choices=["train", "native"], default="train",
                   help="run the network at the checkpoint's training size (default; images resized, flow "
                        "rescaled back, as UFlow evaluates) or at each pair's native size")
    common(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("submit", help="write Sintel / KITTI test-server submissions")
    p.add_argument("benchmark", choices=["sintel", "kitti2015", "kitti2012"])
    p.add_argument("--root", required=True, help="dataset root holding test/ (Sintel) or testing/ (KITTI)")
    p.add_argument("--out", required=True)
    common(p)
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("infer", help="flow of two images, a folder of frames or a video")
    p.add_argument("inputs", nargs="+", help="IMG1 IMG2 | FOLDER | VIDEO")
    p.add_argument("--out", required=True)
    p.add_argument("--format", nargs="+", default=["flo", "color"], choices=["flo", "kitti", "color"])
    p.add_argument("--occlusion", action="store_true", help="also write forward-backward visibility masks")
    p.add_argument("--stride", type=int, default=1, help="frame stride for folders and videos")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--overwrite", action="store_true")
    common(p)
    p.set_defaults(func=cmd_infer)

    p = sub.add_parser("demo", help="train on built-in synthetic data and report (a few minutes on a CPU)")
    p.add_argument("--out", default="nccflow-demo")
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--test-pairs", type=int, default=64)
    common(p, checkpoint=False)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("export", help="export a checkpoint to ONNX, torch.export and/or TorchScript")
    p.add_argument("--checkpoint", required=True, help="nccflow checkpoint file, or a shipped model's name")
    p.add_argument("--out", required=True, help="output path without extension")
    p.add_argument("--format", nargs="+", default=["onnx", "program"], choices=["onnx", "program", "torchscript"],
                   help="onnx (.onnx), program (torch.export, .pt2), torchscript (.ts, deprecated by torch)")
    p.add_argument("--size", type=int, nargs=2, default=[384, 512], metavar=("H", "W"))
    p.add_argument("--opset", type=int, default=18)
    p.add_argument("--device", default=None, help="device to export and check on (default: CUDA when available)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("synth", help="write synthetic pairs to disk in the FlyingChairs layout")
    p.add_argument("--out", required=True)
    p.add_argument("--num", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, nargs=2, default=[384, 512], metavar=("H", "W"))
    p.add_argument("--overwrite", action="store_true")
    common(p, checkpoint=False)
    p.set_defaults(func=cmd_synth)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    from .checkpoint import CheckpointError
    from .config import ConfigError
    from .data import DatasetLayoutError
    from .io import FlowFormatError
    from .train import TrainingError

    try:
        return args.func(args)
    except (CheckpointError, ConfigError, DatasetLayoutError, FlowFormatError, TrainingError, FileExistsError,
            FileNotFoundError, ValueError, ImportError) as e:
        print(f"nccflow {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

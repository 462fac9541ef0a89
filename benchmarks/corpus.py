"""Cost of the corpus run (``nccflow corpus``, :mod:`nccflow.inference.corpus`): one machine against a loop, memory against
the number of clips, and Ray locally against one machine.

The corpus: 22 clips of 5 frames at 144x256 (4 pairs each, 88 pairs), cut from the permissive footage of
../shared/data/footage (4 segments, 30 frames apart, of each video, 2 of the 38-frame udacity-city, 2 of each
frame folder; 24 synthetic moving textures where the footage is absent), written under ``--work``. Every run
computes the same figures: the flow both ways, the label-free figures and the motion statistics, no flow files
(``--format none``, the default).

1. **Loop**: what a user writes by hand in one process: load the estimator once, then for each clip read its pairs
   (:class:`~nccflow.data.Video` streamed, :class:`~nccflow.data.FrameFolder`), ``predict_batch`` both ways in
   batches of 4 and :func:`~nccflow.evaluation.labelfree.label_free_metrics`, the mean magnitude; no table, no markers.
2. **Corpus, one machine**: :func:`nccflow.inference.corpus_run.run_corpus` into a fresh folder (model load included, as in the
   loop). Loop and corpus alternate, ``--rounds`` times each, at torch's default thread count and at 1 thread;
   medians reported, in wall time and in CPU time of the process (the development machine is shared, so wall
   time carries the other jobs' noise; with 2 threads so does CPU time, as waiting threads spin). Target: pairs/s
   within 10 %.
3. **Memory**: peak resident memory (VmHWM) of a fresh process running the corpus over 8, 32 and 128 clips
   (64x112, 3 frames; hard links of 8 clips under distinct names). Target: flat.
4. **Ray locally**: ``run_corpus(ray=True)`` on a local Ray instance of 2 CPUs (2 actors of 1 CPU and 1 torch
   thread each), once with ``ray.init`` inside the timing (what ``nccflow corpus --ray`` costs from a cold start)
   and once on the running instance (a cluster that is already up). Target: at most 25 % over the one-machine run.

Run as ``python benchmarks/corpus.py`` (about 15 minutes on the busy 2-core development machine); output in
``benchmarks/corpus.txt``.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT / "tests"))
from paths import FOOTAGE  # noqa: E402

SIZE = (144, 256)


def _video(path: Path, frames, size) -> None:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.height, stream.width = size
        stream.pix_fmt = "yuv420p"
        stream.options = {"qscale": "2"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _resize(frame: np.ndarray, size) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(frame).resize((size[1], size[0]), Image.BILINEAR))


def build_corpus(root: Path, size=SIZE, frames: int = 5, per_video: int = 4, per_folder: int = 2) -> str:
    """Write the clips under ``root``; returns where they came from."""
    import av

    from nccflow.core.io import read_image, write_image

    root.mkdir(parents=True, exist_ok=True)
    permissive = FOOTAGE / "permissive"
    if not permissive.is_dir():
        rng = np.random.default_rng(0)
        for i in range(per_video * 5 + per_folder * 2):
            tex = np.kron(rng.integers(0, 256, (size[0] // 4 + 10, size[1] // 4 + 10, 3), dtype=np.uint8),
                          np.ones((4, 4, 1), np.uint8))
            _video(root / f"synthetic-{i:02d}.mp4", [tex[2 * t:2 * t + size[0], 3 * t:3 * t + size[1]]
                                                     for t in range(frames)], size)
        return "synthetic moving textures (../shared/data/footage absent)"
    gap = 30
    for video in sorted(permissive.glob("*.mp4")):
        kept = []
        with av.open(str(video)) as container:
            for t, frame in enumerate(container.decode(video=0)):
                if len(kept) == per_video * frames:
                    break
                if t % gap < frames:
                    kept.append(_resize(frame.to_ndarray(format="rgb24"), size))
        for s in range(len(kept) // frames):
            _video(root / f"{video.stem}-{s}.mp4", kept[s * frames:(s + 1) * frames], size)
    for folder in sorted(p for p in permissive.iterdir() if p.is_dir()):
        names = sorted(folder.iterdir())
        for s in range(per_folder):
            target = root / f"{folder.name}-{s}"
            target.mkdir()
            for t, name in enumerate(names[gap * s:gap * s + frames]):
                write_image(target / f"frame_{t:04d}.png", _resize(read_image(name), size))
    return f"{permissive} cut down"


def loop(clips: Path, batch_size: int = 4) -> tuple[int, float, float]:
    """The hand-written loop: (pairs, wall seconds, CPU seconds of this process)."""
    from nccflow import load_estimator
    from nccflow.data import FrameFolder, Video
    from nccflow.evaluation.labelfree import label_free_metrics
    from nccflow.inference.corpus import corpus_items

    start, cpu = time.perf_counter(), time.process_time()
    est = load_estimator("footage-cpu", device="cpu")
    pairs = 0
    for item in corpus_items(clips):
        path = Path(item.path)
        if path.is_dir():
            ds = FrameFolder(path)
            samples = (ds[i] for i in range(len(ds)))
        else:
            samples = Video(path).stream()
        chunk, means, figures = [], [], []
        for sample in [*samples, None]:
            if sample is not None:
                chunk.append(sample["images"])
            if chunk and (sample is None or len(chunk) == batch_size):
                x1, x2 = torch.stack([c[0] for c in chunk]), torch.stack([c[1] for c in chunk])
                flows = est.predict_batch(torch.cat([x1, x2]), torch.cat([x2, x1])).flow
                figures += label_free_metrics(x1, x2, flows[:len(chunk)], flows[len(chunk):])
                means.append(float(flows[:len(chunk)].norm(dim=1).mean()))
                pairs += len(chunk)
                chunk = []
    return pairs, time.perf_counter() - start, time.process_time() - cpu


def corpus(clips: Path, out: Path, **options) -> tuple[int, float, float]:
    """The corpus run into a fresh folder: (pairs, wall seconds, CPU seconds of this process)."""
    from nccflow.inference.corpus_run import run_corpus

    shutil.rmtree(out, ignore_errors=True)
    start, cpu = time.perf_counter(), time.process_time()
    summary = run_corpus(clips, out, progress=False, **options)
    assert summary.errors == 0, summary.error_rows
    return summary.pairs, time.perf_counter() - start, time.process_time() - cpu


def memory_case(clips: Path, out: Path) -> None:
    from _timing import _vm_hwm_kib

    corpus(clips, out)
    print(_vm_hwm_kib() / 1024)


def _load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="/tmp/nccflow-corpus-bench")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--memory-case", nargs=2, metavar=("CLIPS", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--skip-ray", action="store_true")
    args = parser.parse_args()
    if args.memory_case:
        memory_case(Path(args.memory_case[0]), Path(args.memory_case[1]))
        return
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    clips = work / "clips"
    origin = build_corpus(clips)
    n_clips = len(list(clips.iterdir()))
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPU cores, {torch.get_num_threads()} torch threads, "
          f"torch {torch.__version__}, {'CUDA' if torch.cuda.is_available() else 'no GPU'}; "
          f"load average at start {_load()} (the machine is shared: other jobs run beside this one)")
    print(f"corpus: {n_clips} clips of 5 frames at {SIZE[0]}x{SIZE[1]} from {origin}; every run: flow both ways, "
          "label-free figures, motion statistics, no flow files\n")

    # 1-2: the loop and the corpus run, alternating, at the default 2 threads and at 1
    default_threads = torch.get_num_threads()
    corpus_rates = {}
    for threads in dict.fromkeys((default_threads, 1)):
        torch.set_num_threads(threads)
        rates: dict[str, list[float]] = {"loop": [], "corpus": []}
        cpu_rates: dict[str, list[float]] = {"loop": [], "corpus": []}
        for r in range(args.rounds):
            for name in (("loop", "corpus") if r % 2 == 0 else ("corpus", "loop")):
                pairs, seconds, cpu = loop(clips) if name == "loop" else corpus(clips, work / "out")
                rates[name].append(pairs / seconds)
                cpu_rates[name].append(pairs / cpu)
                print(f"{threads} thread(s), round {r + 1} {name}: {pairs} pairs in {seconds:.1f} s = "
                      f"{pairs / seconds:.3f} pairs/s; {cpu:.1f} CPU s = {pairs / cpu:.3f} pairs per CPU second "
                      f"(load {_load()})")
        loop_rate, corpus_rate = (statistics.median(rates[k]) for k in ("loop", "corpus"))
        loop_cpu, corpus_cpu = (statistics.median(cpu_rates[k]) for k in ("loop", "corpus"))
        ratio, cpu_ratio = corpus_rate / loop_rate, corpus_cpu / loop_cpu
        verdict = "met" if min(ratio, cpu_ratio) >= 0.9 else "MISSED" if max(ratio, cpu_ratio) < 0.9 else \
            "met in one measure"
        print(f"one machine, {threads} thread(s), medians of {args.rounds}: wall: loop {loop_rate:.3f} pairs/s, "
              f"corpus {corpus_rate:.3f} pairs/s, corpus / loop = {ratio:.3f}; CPU time of the process (less "
              f"sensitive to the other jobs): loop {loop_cpu:.3f}, corpus {corpus_cpu:.3f} pairs per CPU second, "
              f"corpus / loop = {cpu_ratio:.3f} (target >= 0.90: {verdict})\n")
        corpus_rates[threads] = corpus_rate
    torch.set_num_threads(default_threads)
    start = time.perf_counter()
    from nccflow.inference.corpus_run import run_corpus

    again = run_corpus(clips, work / "out", progress=False)
    print(f"rerun with every clip finished: {again.skipped} skipped in {time.perf_counter() - start:.2f} s "
          "(model load and marker checks)\n")

    # 3: memory against the number of clips
    small = work / "small"
    build_corpus(small, size=(64, 112), frames=3, per_video=1, per_folder=1)
    originals = sorted(small.glob("*.mp4"))
    peaks = {}
    for n in (8, 32, 128):
        folder = work / f"memory-{n}"
        folder.mkdir()
        for i in range(n):
            os.link(originals[i % len(originals)], folder / f"clip-{i:04d}.mp4")
        out = subprocess.run([sys.executable, __file__, "--memory-case", str(folder), str(work / f"memory-out-{n}")],
                             check=True, capture_output=True, text=True)
        peaks[n] = float(out.stdout.strip().splitlines()[-1])
    growth = peaks[128] - peaks[8]
    print("memory (peak resident set of a fresh process, 64x112 clips of 3 frames): " +
          ", ".join(f"{n} clips {mib:.0f} MiB" for n, mib in peaks.items()) +
          f"; 8 -> 128 clips: {growth:+.0f} MiB ({'flat' if abs(growth) < 0.05 * peaks[8] else 'NOT flat'})\n")

    # 4: Ray locally, 2 CPUs
    if args.skip_ray:
        return
    import ray

    start = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    init_s = time.perf_counter() - start
    try:
        pairs, seconds, _ = corpus(clips, work / "ray-out", ray=True)
        warm_pairs, warm_s, _ = corpus(clips, work / "ray-out", ray=True)
    finally:
        ray.shutdown()
    print(f"Ray local (2 CPUs, 2 actors x 1 thread): ray.init {init_s:.1f} s; first run {seconds:.1f} s "
          f"({pairs / seconds:.3f} pairs/s), second run on the running instance {warm_s:.1f} s "
          f"({warm_pairs / warm_s:.3f} pairs/s)")
    for threads, rate in corpus_rates.items():
        cold = (seconds + init_s) / (pairs / rate)
        warm = warm_s / (warm_pairs / rate)
        print(f"Ray / one machine at {threads} thread(s) ({pairs / rate:.1f} s): {cold:.3f} from a cold start "
              f"(ray.init + actors + work), {warm:.3f} on a running instance (actors + work) (target <= 1.25: "
              f"{'met' if cold <= 1.25 else 'MISSED'} cold, {'met' if warm <= 1.25 else 'MISSED'} running)")
    print(f"load average at the end {_load()} (Ray's actors ran on 1 thread each; wall time only: their CPU time is "
          "in other processes)")


if __name__ == "__main__":
    main()

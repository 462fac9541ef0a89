"""Outputs written as a database writes them: atomic, owned, bounded (issue 22). One test per case of the
issue, reproduced as the user hit it: a real file-size limit (``ulimit -f``), real links made while a command
runs, two real processes, real videos, real SIGTERM and kill -9."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

from nccflow.cli.main import main
from nccflow.core.io import read_flow, read_image, write_flow, write_image
from nccflow.core.outputs import LOCK, MANIFEST, read_manifest

from .helpers import terminate_when, write_moving_frames

SMALL = ["--set", "data.synthetic.size=[64,64]", "--set", "data.train=synthetic:16:0", "--set", "data.val=",
         "--set", "data.workers=0", "--set", "log_every=1", "--set", "tensorboard=false", "--no-progress"]
NCCFLOW = [sys.executable, "-m", "nccflow"]


def _train(out, *args):
    return main(["train", "--out", str(out), *SMALL, *args])


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err


def _run(cmd, limit_kb=None, env=None, **kwargs):
    """Run an nccflow command in a real process, under a real file-size limit when asked."""
    if limit_kb is not None:  # ulimit -f: writes past it fail with EFBIG (Python ignores SIGXFSZ)
        cmd = ["bash", "-c", f"ulimit -f {limit_kb}; exec \"$@\"", "nccflow", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=300,
                          **kwargs)


def _stderr_line(result, *needles, code=2):
    """The one error line of a command (log lines aside), holding every needle."""
    err = result.stderr.strip()
    errors = [line for line in err.splitlines() if " error: " in line]
    assert result.returncode == code and "Traceback" not in err and len(errors) == 1, err
    for needle in needles:
        assert needle in errors[0], err
    return errors[0]


def _frames(folder, count, size=(48, 64), seed=0, step=2):
    """A folder of ``count`` PNG frames of a texture moving right by ``step`` px per frame."""
    return write_moving_frames(folder, count, size, seed, step)


def _video(path, frames):
    """An MPEG-4 video (PyAV) of the given uint8 (H, W, 3) frames."""
    import av

    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _cuts_only(count, size=(96, 128)):
    """Frames that each differ completely from the one before: every pair is across a scene cut."""
    colours = [(230, 20, 20), (20, 200, 30), (20, 30, 220), (240, 240, 20)]
    return [np.full((*size, 3), colours[t % len(colours)], np.uint8) for t in range(count)]


def _temps(folder):
    return [p for p in folder.rglob(".*.tmp")]


# ------------------------------------------------------------------------------------------------ data loss
def test_resuming_another_runs_checkpoint_does_not_delete_this_runs_checkpoints(tmp_path, capsys):
    ra, rb = tmp_path / "rA", tmp_path / "rB"
    assert _train(rb, "--steps", "3") == 0
    assert _train(ra, "--steps", "2", "--set", "checkpoint_every=1") == 0
    own = sorted(p.name for p in (ra / "checkpoints").glob("step_*.pt"))
    capsys.readouterr()
    other = rb / "checkpoints" / "step_00000003.pt"
    assert _train(ra, "--steps", "5", "--resume", str(other)) == 2
    _one_line_error(capsys, str(ra), "would mix two runs", "--overwrite")
    assert sorted(p.name for p in (ra / "checkpoints").glob("step_*.pt")) == own
    # Rotation counts only the checkpoints the run wrote (its manifest), not a file copied in beside them.
    rc = tmp_path / "rC"
    assert _train(rc, "--steps", "2", "--set", "checkpoint_every=1", "--set", "keep_last=1") == 0
    copied = rc / "checkpoints" / "step_00000000.pt"
    copied.write_bytes(other.read_bytes())
    assert _train(rc, "--steps", "4", "--resume") == 0
    assert sorted(p.name for p in (rc / "checkpoints").glob("step_*.pt")) == ["step_00000000.pt", "step_00000004.pt"]


def test_overwrite_delete_removes_only_the_runs_own_files(tmp_path):
    out = tmp_path / "run"
    assert _train(out, "--steps", "2", "--set", "checkpoint_every=1", "--set", "tensorboard=true") == 0
    mine = out / "checkpoints" / "my_best_model.pt"
    mine.write_bytes(b"the user's own model")
    (out / "tensorboard").mkdir(exist_ok=True)
    (out / "tensorboard" / "notes.txt").write_text("my notes")
    (out / "notes.md").write_text("more notes")
    assert _train(out, "--steps", "1", "--overwrite", "--delete-old") == 0
    assert mine.read_bytes() == b"the user's own model"
    assert (out / "tensorboard" / "notes.txt").read_text() == "my notes" and (out / "notes.md").is_file()
    assert sorted(p.name for p in (out / "checkpoints").glob("step_*.pt")) == ["step_00000001.pt"]
    assert not list((out / "tensorboard").glob("events.out.tfevents.*"))


def test_synth_overwrite_keeps_real_flyingchairs_pairs(tmp_path):
    chairs = tmp_path / "FlyingChairs_copy"
    (chairs / "data").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for n in ("00001", "00002", "00003"):  # "real" pairs: written by another tool, not by nccflow synth
        for k in ("img1", "img2"):
            Image.fromarray((rng.random((32, 32, 3)) * 255).astype(np.uint8)).save(chairs / "data" / f"{n}_{k}.ppm")
        write_flow(chairs / "data" / f"{n}_flow.flo", rng.standard_normal((32, 32, 2)).astype(np.float32))
    real = {p.name: p.read_bytes() for p in (chairs / "data").iterdir() if not p.name.startswith("00001")}
    assert main(["synth", "--out", str(chairs), "--num", "1", "--size", "32", "32", "--overwrite",
                 "--no-progress"]) == 0
    assert {p.name: p.read_bytes() for p in (chairs / "data").iterdir() if not p.name.startswith("00001")} == real
    # What synth itself wrote is what a later, smaller synth --overwrite removes.
    own = tmp_path / "synth"
    assert main(["synth", "--out", str(own), "--num", "3", "--size", "32", "32", "--no-progress"]) == 0
    assert main(["synth", "--out", str(own), "--num", "1", "--size", "32", "32", "--overwrite", "--no-progress"]) == 0
    assert sorted(p.name[:5] for p in (own / "data").iterdir()) == ["00001"] * 4


def test_export_refuses_an_existing_or_linked_onnx_sidecar(tmp_path, capsys):
    pytest.importorskip("onnx")
    sidecar = tmp_path / "m.onnx.data"
    sidecar.write_bytes(b"someone's weights")
    assert main(["export", "--out", str(tmp_path / "m"), "--format", "onnx", "--size", "32", "32"]) == 2
    _one_line_error(capsys, "m.onnx.data exists", "--overwrite")
    assert sidecar.read_bytes() == b"someone's weights" and not (tmp_path / "m.onnx").exists()
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"precious")
    (tmp_path / "l.onnx.data").symlink_to(victim)
    t0 = time.perf_counter()
    assert main(["export", "--out", str(tmp_path / "l"), "--format", "onnx", "--size", "32", "32"]) == 2
    _one_line_error(capsys, "l.onnx.data", "symbolic link")
    assert time.perf_counter() - t0 < 20 and victim.read_bytes() == b"precious"


def test_eval_of_two_frame_folders_writes_two_flow_folders(tmp_path, capsys):
    fa, fb = _frames(tmp_path / "fA", 3, seed=1), _frames(tmp_path / "fB", 3, seed=2, step=5)
    wf = tmp_path / "wf"
    args = ["eval", "--data", f"frames:{fa}", "--data", f"frames:{fb}", "--write-flow", str(wf), "--out",
            str(tmp_path / "ev"), "--no-progress"]
    assert main(args) == 0
    folders = sorted(p.name for p in wf.iterdir() if p.is_dir())
    assert folders == ["frames-fA", "frames-fB"]
    a, b = (read_flow(wf / f / "f_000.flo")[0] for f in folders)
    assert not np.array_equal(a, b)
    assert main([*args, "--overwrite"]) == 0
    assert np.array_equal(read_flow(wf / "frames-fA" / "f_000.flo")[0], a)


def test_two_concurrent_infers_into_one_folder_do_not_interleave(tmp_path):
    fa, fb = _frames(tmp_path / "A", 11, size=(64, 96), seed=1), _frames(tmp_path / "B", 11, size=(64, 96), seed=2)
    out = tmp_path / "out"
    procs = [subprocess.Popen([*NCCFLOW, "infer", str(f), "--out", str(out), "--no-progress"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for f in (fa, fb)]
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    codes = sorted(r[0] for r in results)
    assert codes == [0, 2], results
    winner, loser = (results[0], results[1]) if results[0][0] == 0 else (results[1], results[0])
    assert "wrote 20 files" in winner[1] and "Traceback" not in loser[2]
    assert "in use by another nccflow infer" in loser[2] or "exists" in loser[2], loser[2]
    source = (fa if winner is results[0] else fb).resolve()
    entries = [json.loads(line) for line in (out / MANIFEST).read_text().splitlines()]
    assert len(entries) == 20 and {e["source"] for e in entries} == {str(source)}
    assert not (out / LOCK).exists()


# ------------------------------------------------------------------------------------------------ security
def test_a_link_made_in_the_output_folder_while_infer_runs_is_not_followed(tmp_path):
    frames = _frames(tmp_path / "frames", 12, size=(96, 128))
    out, outside = tmp_path / "out", tmp_path / "outside"
    outside.mkdir()
    victims = {}
    proc = subprocess.Popen([*NCCFLOW, "infer", str(frames), "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not list(out.glob("*.flo")) and proc.poll() is None and time.time() < deadline:
            time.sleep(0.002)
        for t in range(10, 5, -1):  # the outputs of the later pairs, not written yet: links to files outside
            victim = outside / f"victim_{t}"
            victim.write_text(f"precious {t}")
            try:
                (out / f"f_{t:03d}_flow.png").symlink_to(victim)
            except FileExistsError:  # already written (a fast machine): no link there
                break
            victims[victim] = victim.read_text()
        code = proc.wait(timeout=300)
    finally:
        proc.kill()
    _, err = proc.communicate()
    assert victims and {v: v.read_text() for v in victims} == victims  # nothing outside the folder was written
    assert code == 2 and "Traceback" not in err and "f_00" in err and "not replaced" in err, err
    assert not _temps(out) and not (out / LOCK).exists()


# ------------------------------------------------------------------------------------------------ interrupts
def test_kill_9_during_infer_leaves_no_truncated_output(tmp_path):
    frames = _frames(tmp_path / "frames", 3, size=(768, 768))
    out = tmp_path / "out"
    cmd = [*NCCFLOW, "infer", str(frames), "--out", str(out), "--no-progress", "--batch-size", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 200
        while proc.poll() is None and time.time() < deadline and not list(out.glob("*_flow.png")):
            time.sleep(0.001)
        os.kill(proc.pid, signal.SIGKILL)  # the moment the first colour image appears under its name
    finally:
        proc.kill()
        proc.wait()
    pngs = list(out.glob("*_flow.png"))
    assert pngs
    for png in pngs:  # each output under its final name is whole
        assert read_image(png).shape == (768, 768, 3)
    for flo in out.glob("*.flo"):
        assert read_flow(flo)[0].shape == (768, 768, 2)
    assert main([*cmd[3:], "--overwrite"]) == 0  # the rerun: the killed run's lock is stale, its temporaries go
    assert len(list(out.glob("*.flo"))) == 2 and not _temps(out)


_UNDER_LIMIT = """import resource, sys
from nccflow.cli.main import main
for limit, args in {commands!r}:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))  # what ulimit -f sets
    print("exit", main(args), flush=True)
    print("---", file=sys.stderr, flush=True)
"""


def test_full_disk_during_infer_eval_synth_and_train_is_one_line_and_leaves_no_torn_file(tmp_path):
    # One process under a real file-size limit runs the commands as the command line does (nccflow.cli.main.main).
    frames = _frames(tmp_path / "frames", 3, size=(96, 128))
    inf, ev, syn, run = (tmp_path / n for n in ("inf", "ev", "syn", "run"))
    assert _train(run, "--steps", "2") == 0
    good = (run / "checkpoints" / "step_00000002.pt").read_bytes()
    commands = [(12 << 10, ["infer", str(frames), "--out", str(inf), "--no-progress"]),  # limits in bytes
                (256, ["eval", "--data", "synthetic:1:3", "--out", str(ev), "--no-progress"]),
                (8 << 10, ["synth", "--out", str(syn), "--num", "2", "--size", "64", "64", "--no-progress"]),
                (64 << 10, ["train", "--out", str(run), "--steps", "4", "--resume", *SMALL])]
    r = _run([sys.executable, "-c", _UNDER_LIMIT.format(commands=commands)])
    assert [line for line in r.stdout.splitlines() if line.startswith("exit")] == ["exit 2"] * 4, r.stdout + r.stderr
    outputs = r.stderr.split("---\n")
    for err, needles in zip(outputs, (["f_000.flo"], ["results.json"], ["00001_"],
                                      ["step_00000004.pt", str(run / "checkpoints"), "step_00000002.pt", "intact"])):
        _stderr_line(subprocess.CompletedProcess([], 2, "", err), "File too large", *needles)
    assert not list(inf.glob("*.flo")) and not (ev / "results.json").exists() and not list(syn.rglob("*.flo"))
    assert all(read_image(p).shape == (64, 64, 3) for p in syn.rglob("*.ppm"))  # what was written is whole
    assert (run / "checkpoints" / "step_00000002.pt").read_bytes() == good
    assert not any(_temps(f) for f in (inf, ev, syn, run)) and not (run / LOCK).exists()


def test_sigterm_during_training_saves_a_checkpoint_and_releases_the_lock(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([*NCCFLOW, "train", "--out", str(out), "--steps", "5000", *SMALL], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    code, stdout, stderr = terminate_when(proc, lambda: metrics.is_file() and metrics.read_text().count("\n") >= 2)
    assert code == 130, stderr
    assert "interrupted by SIGTERM" in stdout + stderr and "interrupted at step" in stdout
    assert list((out / "checkpoints").glob("step_*.pt")) and not (out / LOCK).exists()


# ------------------------------------------------------------------------------------------------ wrong results
def test_infer_into_its_own_input_folder_is_refused(tmp_path, capsys):
    frames = _frames(tmp_path / "sf", 3)
    before = sorted(p.name for p in frames.iterdir())
    assert main(["infer", str(frames), "--out", str(frames), "--no-progress"]) == 2
    _one_line_error(capsys, "--out", "folder of frames")
    assert sorted(p.name for p in frames.iterdir()) == before


def test_infer_overwrite_with_a_larger_stride_leaves_no_stale_files(tmp_path):
    frames = _frames(tmp_path / "frames", 21, size=(32, 32))
    out = tmp_path / "out"
    mine = out / "f_005_flow.png.notes"
    assert main(["infer", str(frames), "--out", str(out), "--no-progress"]) == 0
    assert len(list(out.glob("*.flo"))) == 20
    mine.write_text("the user's own file")
    assert main(["infer", str(frames), "--out", str(out), "--stride", "20", "--overwrite", "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "f_000.flo", "f_000_flow.png", "f_005_flow.png.notes"]
    assert read_manifest(out) == ["f_000.flo", "f_000_flow.png"]


def test_infer_overwrite_keeps_the_outputs_of_another_clip(tmp_path):
    a, b = _frames(tmp_path / "a", 3, size=(32, 32)), _frames(tmp_path / "b", 3, size=(32, 32), seed=3)
    for p in b.iterdir():
        p.rename(b / p.name.replace("f_", "g_"))
    out = tmp_path / "out"
    assert main(["infer", str(a), "--out", str(out), "--no-progress"]) == 0
    assert main(["infer", str(b), "--out", str(out), "--no-progress", "--overwrite"]) == 0
    assert sorted(p.name for p in out.glob("*.flo")) == ["f_000.flo", "f_001.flo", "g_000.flo", "g_001.flo"]


def test_demo_overwrite_with_fewer_test_pairs_leaves_no_stale_panels(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "1", "--test-pairs", "4", "--no-progress"]) == 0
    assert len(list((out / "panels").glob("*.png"))) == 4
    assert main(["demo", "--out", str(out), "--steps", "1", "--test-pairs", "2", "--no-progress",
                 "--overwrite"]) == 0
    assert sorted(p.name for p in (out / "panels").iterdir()) == ["pair_00.png", "pair_01.png"]


def test_export_into_a_folder_and_bad_out_or_opset(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "expdir").mkdir()
    assert main(["export", "--out", "expdir/", "--format", "torchscript", "--size", "32", "32"]) == 0
    assert (tmp_path / "expdir" / "model.ts").is_file() and not (tmp_path / "expdir.ts").exists()
    capsys.readouterr()
    assert main(["export", "--out", "", "--format", "torchscript", "--size", "32", "32"]) == 2
    _one_line_error(capsys, "argument --out")
    if pytest.importorskip("onnx"):
        for opset in ("99", "10"):
            assert main(["export", "--out", "m", "--format", "onnx", "--size", "32", "32", "--opset", opset]) == 2
            _one_line_error(capsys, "argument --opset", opset)
    assert not list(tmp_path.glob("m.*"))


def test_resume_without_steps_keeps_the_runs_length(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "--steps", "2") == 0
    capsys.readouterr()
    assert _train(out, "--resume") == 2  # not silently extended to the preset's length
    _one_line_error(capsys, "already at step 2", "--steps")


# ------------------------------------------------------------------------------------------------ memory
def test_pixel_limit_applies_to_video_frames(tmp_path, capsys, monkeypatch):
    clip = _video(tmp_path / "big.mp4", [np.zeros((48, 64, 3), np.uint8)] * 3)
    monkeypatch.setenv("NCCFLOW_MAX_PIXELS", "3000")  # the 64x48 frames are 3072 px
    assert main(["infer", str(clip), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    _one_line_error(capsys, "big.mp4", "64x48", "NCCFLOW_MAX_PIXELS")
    monkeypatch.setenv("NCCFLOW_MAX_PIXELS", "abc")
    assert main(["infer", str(clip), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    _one_line_error(capsys, "NCCFLOW_MAX_PIXELS='abc'")
    r = _run([*NCCFLOW, "--help"], env={"NCCFLOW_MAX_PIXELS": "abc"})
    assert r.returncode == 0
    r = _run([*NCCFLOW, "infer", str(clip), "--out", str(tmp_path / "o")], env={"NCCFLOW_MAX_PIXELS": "abc"})
    _stderr_line(r, "NCCFLOW_MAX_PIXELS")


def test_a_pair_too_large_for_memory_is_refused_before_inference(tmp_path):
    big = np.zeros((4000, 4000, 3), np.uint8)
    for name in ("a", "b"):
        write_image(tmp_path / f"{name}.png", big)
    limit_kb = 4 * 1024 * 1024  # an address-space limit of 4 GiB: too little to infer the 16 Mpx pair
    cmd = f"ulimit -v {limit_kb}; exec \"$@\""
    r = subprocess.run(["bash", "-c", cmd, "x", *NCCFLOW, "infer", str(tmp_path / "a.png"), str(tmp_path / "b.png"),
                        "--out", str(tmp_path / "o"), "--no-progress"], capture_output=True, text=True, timeout=300)
    _stderr_line(r, "a.png", "4000x4000", "GiB", "downscale")
    assert not list((tmp_path / "o").glob("*.flo"))


_PEAK = """import resource, sys
from nccflow.data import from_spec
peaks = []
for path in sys.argv[1:]:
    dataset = from_spec("video:" + path)  # cleaned, as eval and training read it
    dataset[0]  # eval --max-samples 1
    del dataset
    peaks.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
print(*peaks)
"""


def test_cleaning_a_video_streams_memory_flat_in_its_length(tmp_path):
    rng = np.random.default_rng(0)
    base = (rng.random((480, 640 + 2 * 200, 3)) * 255).astype(np.uint8)
    frames = [np.ascontiguousarray(base[:, 2 * t:2 * t + 640]) for t in range(200)]
    short, long = _video(tmp_path / "short.mp4", frames[:40]), _video(tmp_path / "long.mp4", frames)
    r = _run([sys.executable, "-c", _PEAK, str(short), str(long)])
    assert r.returncode == 0, r.stderr
    after_short, after_long = (float(v) for v in r.stdout.split())
    # Decoding the clip whole would hold 200 frames of 0.9 MB (the peak would grow by about 150 MiB).
    assert after_long - after_short < 40, (after_short, after_long)


def test_a_clip_that_cleaning_empties_is_one_line_in_eval_and_train(tmp_path, capsys):
    clip = _video(tmp_path / "cuts.mp4", _cuts_only(8))
    assert main(["eval", "--data", f"video:{clip}", "--out", str(tmp_path / "ev"), "--no-progress"]) == 2
    _one_line_error(capsys, "cuts.mp4", "cleaning kept none of its 7 pair(s)", "7 across")
    assert main(["train", "--preset", "footage", "--data", f"video:{clip}", "--val-data", "", "--out",
                 str(tmp_path / "run"), "--set", "data.workers=0", "--no-progress"]) == 2
    _one_line_error(capsys, "cuts.mp4", "cleaning kept none")


def test_absurd_network_options_are_refused_before_allocating(tmp_path, capsys):
    assert _train(tmp_path / "run", "--steps", "1", "--set", "model.options.channels=100000") == 2
    _one_line_error(capsys, "model.options", "parameters", "GiB")


# ------------------------------------------------------------------------------------------------ one-line errors
def test_one_line_errors_for_seed_train_out_dot_and_foreign_lock(tmp_path, capsys, monkeypatch, caplog):
    with pytest.raises(SystemExit) as e:
        main(["train", "--seed", "-1", "--out", str(tmp_path / "r")])
    assert e.value.code == 2
    _one_line_error(capsys, "--seed", "-1")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    assert _train(".", "--steps", "1") == 0
    assert _train(".", "--steps", "1", "--overwrite") == 0
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert list(tmp_path.parent.glob(f"{tmp_path.name}.old-*/checkpoints/step_00000001.pt"))
    # A lock whose pid now belongs to an unrelated live process is stale (its start time differs) ...
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        run = tmp_path / "locked"
        run.mkdir()
        (run / LOCK).write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname(), "started": "earlier",
                                            "process_start": "1", "command": "train"}))
        assert _train(run, "--steps", "1") == 0
        assert "now belongs to an unrelated process" in caplog.text
        # ... and a lock of the old format (no start time) held by a live pid says how to check it.
        (run / LOCK).write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname(), "started": "x"}))
        capsys.readouterr()
        assert _train(run, "--steps", "2", "--resume") == 2
        _one_line_error(capsys, f"pid {sleeper.pid}", f"ps -p {sleeper.pid}", str(run / LOCK))
    finally:
        sleeper.kill()
        sleeper.wait()


def test_video_with_existing_outputs_is_refused_before_adaptation(tmp_path, capsys):
    clip = tmp_path / "clip.mp4"
    _video(clip, [np.ascontiguousarray(np.roll(np.tile(np.arange(64, dtype=np.uint8)[None, :, None] * 4, (48, 1, 3)),
                                               2 * t, axis=1)) for t in range(4)])
    out = tmp_path / "o"
    assert main(["infer", str(clip), "--out", str(out), "--no-progress"]) == 0
    stamp = {p: p.stat().st_mtime_ns for p in out.glob("clip_*")}
    capsys.readouterr()
    assert main(["infer", str(clip), "--out", str(out), "--adapt-steps", "1", "--no-progress"]) == 2
    captured = capsys.readouterr()
    assert "adapted" not in captured.out and "exists" in captured.err and len(captured.err.splitlines()) == 1
    assert {p: p.stat().st_mtime_ns for p in out.glob("clip_*")} == stamp


def test_a_second_session_into_an_output_folder_is_refused(tmp_path):
    """The lock and the manifest are one API for every command (corpus included)."""
    from nccflow.core.outputs import OutputFolder, OutputFolderError

    with OutputFolder(tmp_path / "o", command="corpus") as first:
        first.write_bytes("a.txt", "x")
        with pytest.raises(OutputFolderError, match="in use by another nccflow corpus"):
            OutputFolder(tmp_path / "o", command="infer").acquire()
    assert read_manifest(tmp_path / "o") == ["a.txt"] and not (tmp_path / "o" / LOCK).exists()


def test_eval_of_frames_of_mixed_sizes_is_one_line(tmp_path, capsys):
    frames = _frames(tmp_path / "mixed", 4, size=(72, 96))
    write_image(frames / "f_002.png", np.zeros((64, 64, 3), np.uint8))
    assert main(["eval", "--data", f"frames:{frames}", "--out", str(tmp_path / "ev"), "--no-progress"]) == 2
    _one_line_error(capsys, "f_002.png", "64x64", "96x72", "one size")

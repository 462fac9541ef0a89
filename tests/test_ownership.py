"""Never delete what nccflow did not write, corpus included, and a first run that tells the truth (issue 38).

One test per case of the issue, as a hostile user tried it: real folders with the user's files in them, real
processes holding the lock, real SIGTERM, a real appended manifest row. Inputs are tiny (clips of 3 frames at
48x64) so that each test takes seconds."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from nccflow.cli.main import main
from nccflow.core.outputs import LOCK, MANIFEST, OutputFolder, manifest_rows

from .helpers import terminate_when as _terminate_when
from .helpers import wait_for as _wait_for
from .helpers import write_moving_frames

NCCFLOW = [sys.executable, "-m", "nccflow"]
SMALL = ["--set", "data.synthetic.size=[64,64]", "--set", "data.train=synthetic:16:0", "--set", "data.val=",
         "--set", "data.workers=0", "--set", "log_every=1", "--set", "tensorboard=false", "--no-progress"]
FAST = ["--no-label-free", "--no-refine", "--classical", "none", "--no-progress", "--precision", "float32"]


def _frames(folder, count=3, size=(48, 64), seed=0, step=2):
    """A folder of ``count`` PNG frames of a texture moving right by ``step`` px per frame."""
    return write_moving_frames(folder, count, size, seed, step)


def _video(path, count=3, size=(48, 64), seed=0):
    import av

    h, w = size
    base = (np.random.default_rng(seed).random((h, w + 2 * count, 3)) * 255).astype(np.uint8)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for t in range(count):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(base[:, 2 * t:2 * t + w]), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.fixture()
def clips(tmp_path):
    """A corpus of three tiny clips, ids k1, k2 (frame folders) and k3 (a video)."""
    root = tmp_path / "clips"
    _frames(root / "k1", seed=1)
    _frames(root / "k2", seed=2)
    pytest.importorskip("av")
    _video(root / "k3.mp4", seed=3)
    return root


def _one_line(err: str, *needles) -> str:
    lines = [line for line in err.strip().splitlines() if " error: " in line or "interrupted" in line]
    assert "Traceback" not in err and len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], err
    return lines[0]




# ------------------------------------------------------------------------------------------------ data loss
def test_corpus_overwrite_into_a_users_folder_keeps_every_user_file(clips, tmp_path, capsys):
    out = tmp_path / "U"
    (out / "items" / "photos").mkdir(parents=True)
    (out / "items" / "k1").mkdir()
    (out / "items" / "photos" / "keep.jpg").write_text("x")
    (out / "items" / "k1" / "my_labels.txt").write_text("x")
    assert main(["corpus", str(clips), "--out", str(out), *FAST]) == 2
    assert "files nccflow did not write are kept" in capsys.readouterr().err
    assert main(["corpus", str(clips), "--out", str(out), *FAST, "--format", "flo", "--overwrite"]) == 0
    assert (out / "items" / "photos" / "keep.jpg").read_text() == "x"
    assert (out / "items" / "k1" / "my_labels.txt").read_text() == "x"
    assert (out / "items" / "k1" / "000000.flo").is_file()
    # In a corpus folder: --overwrite with other settings redoes every clip, and a folder of a clip no longer in
    # the corpus loses only what nccflow wrote there.
    (out / "items" / "myextra").mkdir()
    (out / "items" / "myextra" / "keep.txt").write_text("mine")
    (out / "items" / "k3" / "user.txt").write_text("mine too")
    (tmp_path / "only_k1.txt").write_text(f"{clips / 'k1'}\n")
    assert main(["corpus", str(tmp_path / "only_k1.txt"), "--out", str(out), *FAST, "--overwrite"]) == 0
    assert (out / "items" / "myextra" / "keep.txt").read_text() == "mine"
    assert (out / "items" / "k3" / "user.txt").read_text() == "mine too"
    assert sorted(p.name for p in (out / "items" / "k3").iterdir()) == ["user.txt"]  # nccflow's files went
    assert not (out / "items" / "k2").exists()  # nothing else was in it: the folder went too
    assert (out / "items" / "k1" / "my_labels.txt").read_text() == "x"


def test_corpus_redoing_a_clip_keeps_the_users_files_in_its_folder(clips, tmp_path):
    out = tmp_path / "out"
    assert main(["corpus", str(clips), "--out", str(out), *FAST, "--format", "flo"]) == 0
    (out / "items" / "k1" / "my_notes.txt").write_text("notes")
    (out / "items" / "k2" / "annotations.json").write_text("{}")
    os.utime(clips / "k1" / "f_000.png", ns=(1, time.time_ns()))  # k1's source changed
    (out / "items" / "k2" / "000001.flo").unlink()  # one of k2's outputs is gone
    assert main(["corpus", str(clips), "--out", str(out), *FAST, "--format", "flo"]) == 0
    assert (out / "items" / "k1" / "my_notes.txt").read_text() == "notes"
    assert (out / "items" / "k2" / "annotations.json").read_text() == "{}"
    assert (out / "items" / "k2" / "000001.flo").is_file()
    # An output edited in place is kept beside the redone one, not deleted.
    (out / "items" / "k2" / "000000.flo").write_text("my edited flow")
    (out / "items" / "k2" / "done.json").unlink()
    assert main(["corpus", str(clips), "--out", str(out), *FAST, "--format", "flo"]) == 0
    assert (out / "items" / "k2" / "000000.flo.changed-1").read_text() == "my edited flow"
    assert (out / "items" / "k2" / "000000.flo").stat().st_size > 100
    # A user's file at an output's name that nccflow never wrote is not replaced: the clip is an error row naming it.
    (out / "items" / "k2" / "000000_flow.png").write_text("my picture")
    assert main(["corpus", str(clips), "--out", str(out), *FAST, "--format", "flo,color", "--overwrite"]) == 0
    assert (out / "items" / "k2" / "000000_flow.png").read_text() == "my picture"
    row = json.loads((out / "items" / "k2" / "done.json").read_text())["row"]
    assert row["status"] == "error" and "000000_flow.png" in row["error"] and "did not write it" in row["error"]
    assert (out / "items" / "k2" / "annotations.json").read_text() == "{}"


def test_train_delete_old_in_a_folder_without_a_manifest_deletes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "step_00000001.pt").write_bytes(b"my 11 bytes")
    (out / "checkpoints" / "best.pt").write_bytes(b"mine!")
    assert main(["train", "--out", str(out), "--steps", "1", *SMALL, "--overwrite", "--delete-old"]) == 2
    _one_line(capsys.readouterr().err, str(out), "no manifest", "move them away yourself")
    assert (out / "checkpoints" / "step_00000001.pt").read_bytes() == b"my 11 bytes"
    assert (out / "checkpoints" / "best.pt").read_bytes() == b"mine!"
    assert not list(tmp_path.glob("run.old-*"))


def test_a_manifest_row_alone_does_not_make_a_user_file_nccflows(tmp_path):
    _frames(tmp_path / "in", 2)
    img1, img2 = sorted((tmp_path / "in").iterdir())
    out = tmp_path / "o2"
    assert main(["infer", str(img1), str(img2), "--out", str(out), "--no-progress"]) == 0
    (out / "mynotes.txt").write_text("my notes")
    with open(out / MANIFEST, "a") as f:
        f.write(json.dumps({"file": "mynotes.txt", "command": "infer",
                            "source": f"{img1.resolve()}+{img2.resolve()}"}) + "\n")
    assert main(["infer", str(img1), str(img2), "--out", str(out), "--overwrite", "--no-progress"]) == 0
    assert (out / "mynotes.txt").read_text() == "my notes"
    rows = manifest_rows(out)
    assert all(isinstance(rows[f]["sha256"], str) and rows[f]["size"] == (out / f).stat().st_size
               for f in rows if f != "mynotes.txt")


# ------------------------------------------------------------------------------------------------ the lock
def test_corpus_and_infer_into_one_folder_cannot_both_run(clips, tmp_path, capsys):
    big = _frames(tmp_path / "big", 12, size=(256, 320))
    out = tmp_path / "shared"
    proc = subprocess.Popen([*NCCFLOW, "infer", str(big), "--out", str(out), "--no-progress", "--batch-size", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: (out / LOCK).is_file(), proc)
        assert main(["corpus", str(clips), "--out", str(out), *FAST, "--overwrite"]) == 2
        _one_line(capsys.readouterr().err, "in use by another nccflow infer", f"pid {proc.pid}")
        assert not (out / "items").exists() and not (out / "corpus.json").exists()
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def test_the_corpus_lock_has_the_process_start_and_a_reused_pid_is_stale(clips, tmp_path, caplog):
    out = tmp_path / "out"
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        out.mkdir()
        (out / LOCK).write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname(), "started": "earlier",
                                            "process_start": "1", "command": "corpus"}))
        assert main(["corpus", str(clips / "k3.mp4"), "--out", str(out), *FAST]) == 0
        assert "now belongs to an unrelated process" in caplog.text and not (out / LOCK).exists()
    finally:
        sleeper.kill()
        sleeper.wait()
    proc = subprocess.Popen([*NCCFLOW, "corpus", str(clips), "--out", str(tmp_path / "o2"), *FAST, "--overwrite"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: (tmp_path / "o2" / LOCK).is_file(), proc)
        lock = json.loads((tmp_path / "o2" / LOCK).read_text())
        assert lock["pid"] == proc.pid and lock["command"] == "corpus" and lock["process_start"]
    finally:
        proc.kill()
        proc.wait()


def test_a_lock_that_is_a_folder_a_link_or_of_the_old_format_is_one_line_naming_it(tmp_path, capsys, clips):
    for kind in ("folder", "link"):
        out = tmp_path / kind
        out.mkdir()
        if kind == "folder":
            (out / LOCK).mkdir()
        else:
            (out / LOCK).symlink_to(tmp_path / "nowhere")
        assert main(["corpus", str(clips / "k3.mp4"), "--out", str(out), *FAST]) == 2
        _one_line(capsys.readouterr().err, str(out / LOCK), "remove")
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        out = tmp_path / "old"
        out.mkdir()
        (out / LOCK).write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname(), "started": "x"}))
        assert main(["infer", str(clips / "k1"), "--out", str(out), "--no-progress"]) == 2
        line = _one_line(capsys.readouterr().err, f"ps -p {sleeper.pid}", str(out / LOCK))
        assert "training run" not in line
    finally:
        sleeper.kill()
        sleeper.wait()


# ------------------------------------------------------------------------------------------------ bugs
def test_a_bad_pixel_limit_is_refused_up_front_and_errors_are_retried(clips, tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([*NCCFLOW, "corpus", str(clips), "--out", str(out), *FAST], capture_output=True, text=True,
                       env={**os.environ, "NCCFLOW_MAX_PIXELS": "abc"}, timeout=300)
    assert r.returncode == 2, r.stdout + r.stderr
    _one_line(r.stderr, "NCCFLOW_MAX_PIXELS='abc'")
    assert not (out / "items").exists()
    # a limit the clips exceed: error rows; the rerun without it retries them
    r = subprocess.run([*NCCFLOW, "corpus", str(clips), "--out", str(out), *FAST], capture_output=True, text=True,
                       env={**os.environ, "NCCFLOW_MAX_PIXELS": "1000"}, timeout=300)
    assert r.returncode == 0 and "3 with errors" in r.stdout, r.stdout + r.stderr
    env = {k: v for k, v in os.environ.items() if k != "NCCFLOW_MAX_PIXELS"}
    r = subprocess.run([*NCCFLOW, "corpus", str(clips), "--out", str(out), *FAST], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0 and "3 done now" in r.stdout and "0 with errors" in r.stdout, r.stdout + r.stderr


def test_the_count_of_outputs_that_would_be_replaced_is_what_exists(tmp_path, capsys):
    pytest.importorskip("av")
    clip = _video(tmp_path / "clip.mp4", count=4)
    out = tmp_path / "o"
    assert main(["infer", str(clip), "--out", str(out), "--no-progress"]) == 0
    outputs = sorted(out.glob("clip_*"))
    assert len(outputs) == 6
    for p in outputs[:3]:
        p.unlink()
    capsys.readouterr()
    assert main(["infer", str(clip), "--out", str(out), "--no-progress"]) == 2
    _one_line(capsys.readouterr().err, "(3 output file(s) would be replaced)")


@pytest.mark.parametrize("command", ["infer", "corpus"])
def test_sigterm_to_infer_or_corpus_releases_the_lock_and_says_how_to_finish(command, tmp_path):
    big = _frames(tmp_path / "bigc" / "big", 24, size=(256, 320))
    if command == "corpus":  # three clips, so that the signal lands with work left even on a fast idle machine
        for seed in (1, 2):
            _frames(tmp_path / "bigc" / f"big{seed}", 24, size=(256, 320), seed=seed)
    out = tmp_path / "out"
    extra = ["--batch-size", "1"] + (FAST if command == "corpus" else ["--no-progress"])
    source = big if command == "infer" else big.parent
    proc = subprocess.Popen([*NCCFLOW, command, str(source), "--out", str(out), *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    def written():  # infer stopped with some flows written, so that the rerun meets them (corpus writes at the end)
        return (out / LOCK).is_file() and (command == "corpus" or any(p.suffix == ".flo" for p in out.rglob("*")))

    code, _, err = _terminate_when(proc, written)
    assert code == 128 + signal.SIGTERM, err
    line = _one_line(err, f"nccflow {command}: interrupted (SIGTERM)")
    assert not (out / LOCK).exists() and not list(out.rglob(".*.tmp"))
    # the line says how to finish, and doing what it says finishes
    assert "run it again" in line
    again = ["--overwrite"] if "--overwrite" in line else []
    rerun = subprocess.run([*NCCFLOW, command, str(source), "--out", str(out), *extra, *again], capture_output=True,
                           text=True)
    assert rerun.returncode == 0, (line, rerun.stderr)


@pytest.mark.parametrize("command", ["infer", "corpus"])
def test_a_refused_checkpoint_leaves_the_output_folder_as_it_was(command, clips, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    k1 = clips / "k1"
    source = [str(p) for p in sorted(k1.iterdir())[:2]] if command == "infer" else [str(clips)]
    new = tmp_path / "new" / "out"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    for out in (new, mine):
        assert main([command, *source, "--out", str(out), "--checkpoint", str(bad), "--no-progress"]) == 2
        _one_line(capsys.readouterr().err, str(bad))
    assert not (tmp_path / "new").exists()  # the folders it made are gone, the parent too
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]  # no manifest or lock left in the user's folder


def test_out_an_existing_file_is_one_line(tmp_path, capsys):
    img = _frames(tmp_path / "in", 2)
    a, b = sorted(img.iterdir())
    target = tmp_path / "afile"
    target.write_text("mine")
    assert main(["infer", str(a), str(b), "--out", str(target), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err, str(target), "not a folder")
    assert "Errno" not in line and target.read_text() == "mine"


def test_train_and_synth_refusals_name_flags_that_exist(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), "--steps", "1", *SMALL]) == 0
    capsys.readouterr()
    assert main(["train", "--out", str(out), "--steps", "1", *SMALL]) == 2
    line = _one_line(capsys.readouterr().err, "--overwrite", "--delete-old")
    assert "move|delete" not in line
    assert main(["train", "--out", str(out), "--steps", "1", *SMALL, "--overwrite", "--delete-old"]) == 0  # as said
    syn = tmp_path / "syn"
    assert main(["synth", "--out", str(syn), "--num", "1", "--size", "32", "32", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["synth", "--out", str(syn), "--num", "1", "--size", "32", "32", "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err, "--overwrite")
    assert "overwrite=True" not in line


def test_a_trainer_run_without_with_leaves_the_folder_free_to_resume(tmp_path):
    from nccflow.training.config import load_config
    from nccflow.training.trainer import Trainer

    cfg = load_config("synthetic", overrides=[f"out_dir={tmp_path / 'run'}", "optim.steps=4", "val_every=0",
                                               "data.synthetic.size=[64,64]", "data.train=synthetic:16:0",
                                               "data.workers=0", "tensorboard=false"])
    first = Trainer(cfg, progress=False).run(max_steps=2)
    assert first.step == 2 and not (tmp_path / "run" / LOCK).exists()
    again = Trainer(cfg, resume=True, progress=False).run()
    assert again.step == 4 and not (tmp_path / "run" / LOCK).exists()


# ------------------------------------------------------------------------------------------------ the demo
def test_the_demo_interrupted_says_so_writes_no_report_and_exits_non_zero(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.Popen([*NCCFLOW, "demo", "--out", str(out), "--steps", "1200", "--test-pairs", "2",
                             "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    code, stdout, err = _terminate_when(proc, lambda: (out / "run" / "metrics.jsonl").is_file(), timeout=180)
    assert code == 128 + signal.SIGTERM, err
    assert "nccflow demo: interrupted (SIGTERM)" in err and "no report was written" in err, err
    assert not (out / "report.md").exists() and "demo report" not in stdout
    assert not (out / LOCK).exists() and not (out / "run" / LOCK).exists()


def test_the_demo_estimates_its_length_keeps_a_budget_and_reports_what_ran(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "3", "--test-pairs", "2", "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "demo: training 3 steps: about" in captured.err and "--minutes M" in captured.err, captured.err
    report = (out / "report.md").read_text()
    # self-supervision starts at half the run (step 2 of 3, counting from 0): it ran in the last step
    assert "self-supervision in the last 1 of the 3 training steps" in report, report
    assert "second half" not in report and "black to white" not in report
    from PIL import Image

    panel = Image.open(out / "panels" / "pair_00.png")
    assert panel.width >= 720 and panel.height >= 300  # titled tiles, the colour key and the error scale
    # a budget shorter than the steps asked: the run is cut to what fits, and the report says so
    assert main(["demo", "--out", str(tmp_path / "d2"), "--steps", "1200", "--minutes", "0.02", "--test-pairs",
                 "1", "--no-progress"]) == 0
    report = (tmp_path / "d2" / "report.md").read_text()
    trained = re.search(r"for (\d+) steps \(of --steps 1200: what fits --minutes 0.02", report)
    assert trained and int(trained.group(1)) < 1200, report


def test_what_the_report_says_of_self_supervision_follows_the_steps_that_ran():
    from nccflow.cli.demo import _what_ran
    from nccflow.training.config import load_config

    cfg = load_config("synthetic")
    facts = {"config": cfg, "occlusion_from": 500, "selfsup_from": 600}
    assert "self-supervision did not run" in _what_ran(facts, 400)
    assert "occlusion masking never" in _what_ran(facts, 400)
    assert "self-supervision in the last 600 of the 1200 training steps" in _what_ran(facts, 1200)


def test_an_output_folder_owns_only_files_unchanged_since_written(tmp_path):
    with OutputFolder(tmp_path / "o", command="infer") as folder:
        folder.write_bytes("a.txt", "nccflow's")
        folder.write_bytes("b.txt", "nccflow's too")
    (tmp_path / "o" / "b.txt").write_text("edited by the user")
    with OutputFolder(tmp_path / "o", command="infer") as folder:
        assert folder.owns("a.txt") and not folder.owns("b.txt")
        removed, kept = folder.remove_owned()
    assert [p.name for p in removed] == ["a.txt"] and [p.name for p in kept] == ["b.txt"]
    assert (tmp_path / "o" / "b.txt").read_text() == "edited by the user"


def test_unclear_inputs_are_one_clear_line(tmp_path, capsys):
    from nccflow.core.io import FlowFormatError, read_image

    img = _frames(tmp_path / "in", 2)
    a = sorted(img.iterdir())[0]
    (tmp_path / "dir.png").mkdir()
    assert main(["infer", str(a), str(tmp_path / "dir.png"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err, "dir.png", "is a folder, not an image")
    assert "got 2 paths" not in line
    os.mkfifo(tmp_path / "fifo")
    assert main(["infer", str(a), str(tmp_path / "fifo"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    _one_line(capsys.readouterr().err, "fifo", "not a regular file")
    with pytest.raises(FlowFormatError) as e:
        read_image(a, max_pixels=100)
    assert "(3072 px)" in str(e.value) and "0 Mpx)" not in str(e.value) and "100 px" in str(e.value)


# ------------------------------------------------------------------------------------------------ --overwrite
def test_overwrite_keeps_a_users_file_and_an_edited_output_aside(tmp_path, capsys):
    """--overwrite replaces only what nccflow wrote and is unchanged since: a user's own file at an output's name and
    an output the user edited after nccflow wrote it are kept as NAME.changed-1 (infer and synth alike)."""
    _frames(tmp_path / "in", 2)
    img1, img2 = sorted((tmp_path / "in").iterdir())
    out = tmp_path / "o"
    assert main(["infer", str(img1), str(img2), "--out", str(out), "--format", "flo,color", "--no-progress"]) == 0
    written = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    flo = next(out / n for n in written if n.endswith(".flo"))
    colour = next(out / n for n in written if n.endswith(".png"))
    colour.write_text("my hand-edited picture")
    assert main(["infer", str(img1), str(img2), "--out", str(out), "--format", "flo,color", "--overwrite",
                 "--no-progress"]) == 0
    assert (out / f"{colour.name}.changed-1").read_text() == "my hand-edited picture"
    assert colour.read_bytes()[:4] == b"\x89PNG" and not (out / f"{flo.name}.changed-1").exists()
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / flo.name).write_text("my own flow file")
    assert main(["infer", str(img1), str(img2), "--out", str(fresh), "--overwrite", "--no-progress"]) == 0
    assert (fresh / f"{flo.name}.changed-1").read_text() == "my own flow file"
    syn = tmp_path / "syn"
    (syn / "data").mkdir(parents=True)
    (syn / "data" / "00001_img1.ppm").write_text("real chairs")
    assert main(["synth", "--out", str(syn), "--num", "1", "--size", "32", "32", "--overwrite", "--no-progress"]) == 0
    assert (syn / "data" / "00001_img1.ppm.changed-1").read_text() == "real chairs"


def test_a_users_file_at_the_manifests_name_is_kept(tmp_path):
    _frames(tmp_path / "in", 2)
    img1, img2 = sorted((tmp_path / "in").iterdir())
    out = tmp_path / "o"
    out.mkdir()
    (out / MANIFEST).write_text("not json: my diary\n")
    assert main(["infer", str(img1), str(img2), "--out", str(out), "--no-progress"]) == 0
    assert (out / f"{MANIFEST}.changed-1").read_text() == "not json: my diary\n"
    assert manifest_rows(out)

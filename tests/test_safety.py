"""Nothing a user saved is lost or mixed up, and every mistake gets one clear line (issue 12): one test per
case of the issue, each failing on the code before it."""

import json
import os
import socket
import subprocess
import sys
import time
import tracemalloc

import numpy as np
import pytest
import torch
from PIL import Image

from nccflow.cli.main import main
from nccflow.core.io import FlowFormatError, read_flow, read_image, write_flow, write_image
from nccflow.core.outputs import MANIFEST
from nccflow.data import FlyingChairs
from nccflow.evaluation.evaluate import zero_flow_estimator
from nccflow.inference.estimator import SHIPPED_MODELS
from nccflow.inference.infer import infer_dataset
from nccflow.models.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint

from .helpers import write_moving_bar_video

SMALL = ["--set", "data.synthetic.size=[64,64]", "--set", "data.train=synthetic:16:0", "--set", "data.val=",
         "--set", "data.workers=0", "--set", "log_every=1", "--set", "tensorboard=false", "--no-progress"]


def _train(out, *args):
    return main(["train", "--out", str(out), *SMALL, *args])


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err


# ------------------------------------------------------------------------------------------------ runs
def test_two_concurrent_trainings_into_one_folder(tmp_path, capsys):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "nccflow", "train", "--out", str(out), "--steps", "400", *SMALL]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not (out / ".nccflow.lock").exists() and time.time() < deadline:
            time.sleep(0.05)
        assert (out / ".nccflow.lock").exists()
        assert _train(out, "--steps", "2") == 2
        _one_line_error(capsys, "in use by another training run", f"pid {first.pid}", socket.gethostname())
        assert _train(out, "--steps", "2", "--resume") == 2  # resuming it does not get in either
    finally:
        first.kill()
        first.wait()
    # The killed run left its lock behind: the next run reports it as stale and takes the folder over.
    assert (out / ".nccflow.lock").exists()
    assert _train(out, "--steps", "2", "--overwrite", "--delete-old") == 0
    assert not (out / ".nccflow.lock").exists()


def test_a_second_run_into_a_used_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "--steps", "4", "--set", "checkpoint_every=1", "--set", "keep_last=3") == 0
    old = {p.name: p.read_bytes() for p in (out / "checkpoints").glob("*.pt")}
    assert sorted(old) == ["step_00000002.pt", "step_00000003.pt", "step_00000004.pt"]
    capsys.readouterr()
    assert _train(out, "--steps", "2") == 2  # a new, shorter run would have rotated away its own checkpoints
    _one_line_error(capsys, "holds another run", "step_00000004.pt", "--resume", "--overwrite")
    assert {p.name: p.read_bytes() for p in (out / "checkpoints").glob("*.pt")} == old
    assert _train(out, "--steps", "2", "--set", "checkpoint_every=1") == 2  # other settings: still refused
    assert _train(out, "--steps", "2", "--overwrite") == 0
    moved = list(tmp_path.glob("run.old-*"))
    assert len(moved) == 1 and {p.name for p in (moved[0] / "checkpoints").glob("*.pt")} == set(old)
    assert [p.name for p in (out / "checkpoints").glob("step_*.pt")] == ["step_00000002.pt"]
    assert load_checkpoint(out / "checkpoints" / "step_00000002.pt")["config"]["optim"]["steps"] == 2
    assert _train(out, "--steps", "3", "--overwrite", "--delete-old") == 0
    assert [p.name for p in (out / "checkpoints").glob("step_*.pt")] == ["step_00000003.pt"]
    assert len(list(tmp_path.glob("run.old-*"))) == 1


def test_a_torn_last_metrics_line_is_dropped_on_resume(tmp_path, caplog):
    out = tmp_path / "run"
    assert _train(out, "--steps", "2") == 0
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"step": 3, "total": 3.1')  # a kill in the middle of a write
    assert _train(out, "--steps", "3", "--resume") == 0
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [1, 2, 3]
    assert "is not JSON" in caplog.text and "metrics.jsonl" in caplog.text


def test_unreadable_latest_checkpoint_and_stale_temp_files(tmp_path, caplog):
    out = tmp_path / "run"
    assert _train(out, "--steps", "4", "--set", "checkpoint_every=2") == 0
    ckpts = out / "checkpoints"
    latest = ckpts / "step_00000004.pt"
    latest.write_bytes(latest.read_bytes()[:1000])  # truncated
    (ckpts / ".step_00000006.pt.abc.tmp").write_bytes(b"half a save")
    assert _train(out, "--steps", "5", "--resume") == 0
    assert "resume: using" in caplog.text and "step_00000002.pt" in caplog.text
    assert (ckpts / "step_00000004.pt.unreadable").is_file()  # kept, not deleted
    assert not list(ckpts.glob(".*.tmp"))
    assert load_checkpoint(ckpts / "step_00000005.pt")["step"] == 5
    # A full disk: tests/test_outputs_cases.py::test_full_disk_during_infer_eval_synth_and_train_... (a real ulimit -f).


def test_a_users_file_named_like_a_checkpoint_is_left_as_it_is_on_resume(tmp_path, caplog):
    """A file of the user's at a checkpoint's name, newer than the run's checkpoints: resume skips it and leaves it
    where it is, unchanged, whether the folder has its manifest or lost it (an older nccflow's run, adopted)."""
    out = tmp_path / "run"
    assert _train(out, "--steps", "2") == 0
    ckpts = out / "checkpoints"
    notes = ckpts / "step_00000009.pt"
    notes.write_text("my notes, not a checkpoint")
    assert _train(out, "--steps", "3", "--resume") == 0
    assert notes.read_text() == "my notes, not a checkpoint" and not list(ckpts.glob("*.unreadable"))
    assert "nccflow did not write it" in caplog.text and load_checkpoint(ckpts / "step_00000003.pt")["step"] == 3
    (out / MANIFEST).unlink()
    caplog.clear()
    assert _train(out, "--steps", "4", "--resume") == 0
    assert notes.read_text() == "my notes, not a checkpoint" and not list(ckpts.glob("*.unreadable"))
    assert load_checkpoint(ckpts / "step_00000004.pt")["step"] == 4
    assert str(notes.relative_to(out)) not in (out / MANIFEST).read_text()


def test_resume_reports_only_requested_changes_and_a_reached_budget(tmp_path, capsys, caplog):
    out = tmp_path / "run"
    assert _train(out, "--steps", "2", "--set", "loss.smooth=3") == 0
    caplog.clear()
    assert _train(out, "--steps", "3", "--resume") == 0
    assert "ignored" not in caplog.text
    assert _train(out, "--steps", "4", "--resume", "--set", "loss.non_blocking=0.5") == 0
    assert "requested changes to loss.non_blocking are ignored" in caplog.text
    capsys.readouterr()
    assert _train(out, "--steps", "2", "--resume") == 2
    _one_line_error(capsys, "already at step 4", "optim.steps is 2", "nothing to train")


def test_the_configuration_goes_to_the_run_folder_not_the_terminal(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "--steps", "1") == 0
    captured = capsys.readouterr()
    assert '"photometric_options"' not in captured.out + captured.err
    assert "no validation" in captured.out and "None" not in captured.out and "inf" not in captured.out
    assert json.loads((out / "config.json").read_text())["optim"]["steps"] == 1


# ------------------------------------------------------------------------------------------------ files
@pytest.mark.parametrize("ext", [".png", ".flo", ".pfm"])
def test_non_finite_flow_is_invalid_in_every_format(tmp_path, ext):
    flow = np.ones((4, 5, 2), np.float32)
    flow[1, 2] = [np.nan, 1.0]
    flow[3, 4] = [np.inf, -np.inf]
    write_flow(tmp_path / f"f{ext}", flow)
    back, valid = read_flow(tmp_path / f"f{ext}")
    assert not valid[1, 2] and not valid[3, 4] and valid.sum() == 18
    assert np.allclose(back[valid], 1.0)
    with pytest.raises(FlowFormatError, match="empty 0x0 flow"):
        write_flow(tmp_path / f"empty{ext}", np.zeros((0, 0, 2), np.float32))
    assert not (tmp_path / f"empty{ext}").exists()


def _pair(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("a", "b"):
        write_image(tmp_path / f"{name}.png", (rng.random((32, 48, 3)) * 255).astype(np.uint8))
    return [str(tmp_path / "a.png"), str(tmp_path / "b.png")]


def test_infer_does_not_write_through_a_dangling_link(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    outside = tmp_path / "elsewhere" / "stolen.flo"
    (out / "a.flo").symlink_to(outside)
    assert main(["infer", *_pair(tmp_path), "--out", str(out), "--no-progress"]) == 2
    _one_line_error(capsys, "a.flo", "symbolic link")
    assert not outside.exists() and not (tmp_path / "elsewhere").exists()
    assert main(["infer", *_pair(tmp_path), "--out", str(out), "--no-progress", "--overwrite"]) == 0
    assert not (out / "a.flo").is_symlink() and read_flow(out / "a.flo")[0].shape == (32, 48, 2)
    assert not outside.exists()


def test_output_commands_never_replace_silently(tmp_path, capsys):
    pairs = _pair(tmp_path)
    ev = tmp_path / "eval"
    for attempt, code in ((["--no-progress"], 0), (["--no-progress"], 2), (["--no-progress", "--overwrite"], 0)):
        assert main(["eval", "--data", "synthetic:2:3", "--out", str(ev), *attempt]) == code
    assert "results.json exists" in capsys.readouterr().err
    model = tmp_path / "m"
    assert main(["export", "--out", str(model), "--size", "64", "96", "--format", "program"]) == 0
    stamp = (tmp_path / "m.pt2").stat().st_mtime_ns
    assert main(["export", "--out", str(model), "--size", "64", "96", "--format", "program"]) == 2
    assert "m.pt2 exists" in capsys.readouterr().err and (tmp_path / "m.pt2").stat().st_mtime_ns == stamp
    synth = tmp_path / "synth"
    assert main(["synth", "--out", str(synth), "--num", "3", "--size", "32", "32", "--no-progress"]) == 0
    assert main(["synth", "--out", str(synth), "--num", "1", "--size", "32", "32", "--no-progress"]) == 2
    assert main(["synth", "--out", str(synth), "--num", "1", "--size", "32", "32", "--no-progress",
                 "--overwrite"]) == 0
    assert len(FlyingChairs(synth, "all")) == 1 and len(list((synth / "data").iterdir())) == 4  # img1, img2, flow, occ
    assert main(["infer", *pairs, "--out", str(tmp_path / "i"), "--no-progress"]) == 0
    assert main(["infer", *pairs, "--out", str(tmp_path / "i"), "--no-progress"]) == 2


def test_images_beyond_the_pixel_limit_and_decompression_bombs(tmp_path, capsys):
    Image.new("1", (15000, 15000)).save(tmp_path / "bomb.png")  # 225 Mpx in a few kB
    Image.new("L", (10000, 10000)).save(tmp_path / "huge.png")
    Image.new("L", (64, 64)).save(tmp_path / "ok.png")
    for name in ("bomb.png", "huge.png"):
        with pytest.raises(FlowFormatError, match="exceeds the limit"):
            read_image(tmp_path / name)
    assert read_image(tmp_path / "ok.png").shape == (64, 64, 3)
    with pytest.raises(FlowFormatError, match="exceeds the limit of 0.001 Mpx"):
        read_image(tmp_path / "ok.png", max_pixels=1000)
    assert main(["infer", str(tmp_path / "bomb.png"), str(tmp_path / "bomb.png"), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 2
    _one_line_error(capsys, "bomb.png", "exceeds the limit")


def test_video_inference_streams(tmp_path):
    """Peak Python-side memory of inference on a 4x longer video stays the same: frames are streamed."""
    pytest.importorskip("av")
    from nccflow.data import Video

    peaks = []
    for frames in (12, 48):
        path = tmp_path / f"v{frames}.mp4"
        write_moving_bar_video(path, frames=frames, step=1, size=(240, 320))
        video = Video(path)
        tracemalloc.start()
        written = infer_dataset(zero_flow_estimator(), video, tmp_path / f"out{frames}", formats=["flo"],
                                batch_size=2, progress=False)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert len(written) == frames - 1 and video._frames is None  # never decoded whole
    assert peaks[1] < 1.5 * peaks[0], peaks


def test_checkpoint_options_are_checked_before_allocating(tmp_path):
    data = load_checkpoint(SHIPPED_MODELS["synthetic-cpu"].file)
    data["model"]["options"]["channels"] = 30000  # 32 GB of weights if built
    t = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"is \[16, 3, 3, 3\] in the file but \[30000, 3, 3, 3\]"):
        model_from_checkpoint(data, "evil.pt")
    assert time.perf_counter() - t < 2.0


# ------------------------------------------------------------------------------------------------ command line
def _exit_code(argv) -> int:
    """main()'s return code, or the code of the SystemExit argparse raises for a parsing error."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("argv, needles", [
    (["infer", "a.png", "b.png", "--out", "o", "--batch-size", "0"], ["--batch-size", "positive integer"]),
    (["infer", "A", "B", "--out", "o", "--device", "banana"], ["--device", "banana"]),
    (["infer", "A", "B", "--out", "o", "--device", "cuda"] if not torch.cuda.is_available() else
     ["infer", "A", "B", "--out", "o", "--device", "cuda:99"], ["--device", "cuda"]),
    (["infer", "A", "B", "--out", "/proc/nccflow-test/out"], ["/proc/nccflow-test"]),
    (["export", "--out", "m", "--size", "0", "-5"], ["--size", "positive integers"]),
    (["export", "--out", "m", "--size", "50", "64", "--format", "program"], ["--size", "multiples of 32"]),
    (["infer", "A", "--out", "o"], ["one image has no flow"]),
    (["infer", "A", "B", "--out", "o", "--format", "flo,jpeg"], ["--format", "flo,jpeg"]),
    (["eval", "--data", "nope:x", "--out", "o"], ["unknown name 'nope'"]),
    (["train", "--steps", "-1"], ["--steps", "positive integer"]),
])
def test_command_line_mistakes_are_one_line_exit_2(argv, needles, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _pair(tmp_path)
    argv = [{"A": "a.png", "B": "b.png"}.get(a, a) for a in argv]
    assert _exit_code([*argv, *([] if argv[0] == "export" else ["--no-progress"])]) == 2
    _one_line_error(capsys, *needles)


def test_export_writes_what_the_installed_packages_allow(tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a))
    assert main(["export", "--out", str(tmp_path / "m"), "--size", "64", "96", "--checkpoint", "synthetic-cpu"]) == 0
    out = capsys.readouterr().out
    assert "onnx: skipped" in out and (tmp_path / "m.pt2").is_file() and not (tmp_path / "m.onnx").exists()


def test_help_and_version_do_not_import_torch():
    code = ("import sys, contextlib, io\nfrom nccflow.cli.main import main\n"
            "for argv in (['--help'], ['--version'], ['train', '--help']):\n"
            "    with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
            "        main(argv)\n"
            "print('torch' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "False"


def test_infer_format_and_default_model(tmp_path, capsys):
    pair = _pair(tmp_path)
    # --format no longer swallows the images, and without --checkpoint the shipped model is used.
    assert main(["infer", "--format", "flo", *pair, "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    assert [p.name for p in (tmp_path / "o").iterdir() if p.name != ".nccflow-outputs.jsonl"] == ["a.flo"]
    assert main(["eval", "--data", "synthetic:1:2", "--out", str(tmp_path / "e"), "--no-progress"]) == 0
    assert "footage-cpu.pt" in json.loads((tmp_path / "e" / "results.json").read_text())["synthetic:1:2"][
        "checkpoint"]["path"]


def test_missing_tensorboard_is_said_once(tmp_path, caplog):
    try:
        import torch.utils.tensorboard  # noqa: F401
        pytest.skip("tensorboard is installed here")
    except ImportError:
        pass
    assert main(["train", "--out", str(tmp_path / "r"), "--steps", "2", *SMALL, "--set", "tensorboard=true"]) == 0
    assert caplog.text.count("tensorboard is not installed") == 1


def test_unsafe_checkpoint_message_does_not_teach_how_to_load_it(tmp_path, capsys):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"format": "nccflow-checkpoint", "payload": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path / "evil.pt")
    message = str(err.value)
    assert "holds Python code" in message and "was not loaded" in message
    assert "safe_globals" not in message and "weights_only" not in message


def test_an_internal_error_keeps_its_traceback(tmp_path, monkeypatch):
    import nccflow.evaluation.evaluate

    def bug(*args, **kwargs):
        raise ValueError("an internal bug")

    monkeypatch.setattr(nccflow.evaluation.evaluate, "evaluate", bug)
    with pytest.raises(ValueError, match="an internal bug"):
        main(["eval", "--data", "synthetic:1:2", "--out", str(tmp_path / "e"), "--no-progress"])

"""The corpus run (issue 24): listing, the table, resuming, fault isolation, kill -9 + rerun, and Ray.

The main corpus is cut from the real footage of ../shared/data/footage/permissive (21 clips of 3 frames at
64x112, videos re-encoded with PyAV and frame folders) plus a corrupt and a zero-byte video; without the footage
the same tests run on 21 synthetic clips (a texture moving by a known step), so CI without ../shared still runs
the command, the kill and the Ray path. Every run here uses one torch thread (as each Ray actor does), so the
one-process and Ray flows can be compared to 1e-6.
"""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from paths import FOOTAGE

from nccflow.cli.main import main
from nccflow.core.io import read_flow, read_image, write_image
from nccflow.inference.corpus import (
    COLUMNS,
    CorpusItem,
    FlowStatistics,
    _quantile,
    corpus_items,
    read_table,
)
from nccflow.inference.corpus_run import run_corpus

av = pytest.importorskip("av")
torch = pytest.importorskip("torch")

H, W = 64, 112
FRAMES = 3
ROOT = Path(__file__).resolve().parents[1]


def _write_video(path: Path, frames) -> None:
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"qscale": "2"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _write_frames(folder: Path, frames) -> None:
    folder.mkdir()
    for t, frame in enumerate(frames):
        write_image(folder / f"frame_{t:04d}.png", frame)


def _resize(frame: np.ndarray) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(frame).resize((W, H), Image.BILINEAR))


def _add_broken(root: Path, good: Path) -> None:
    (root / "zero-byte.mp4").write_bytes(b"")
    (root / "corrupt.mp4").write_bytes(good.read_bytes()[:300])  # a header and nothing decodable


def _footage_corpus(root: Path) -> None:
    """21 clips of FRAMES frames: 3 segments (12 frames apart) of each permissive video and frame folder."""
    permissive = FOOTAGE / "permissive"
    for video in sorted(permissive.glob("*.mp4")):
        frames = []
        with av.open(str(video)) as container:
            for t, frame in enumerate(container.decode(video=0)):
                if t >= 2 * 12 + FRAMES:
                    break
                if t % 12 < FRAMES:
                    frames.append(_resize(frame.to_ndarray(format="rgb24")))
        for s in range(3):
            _write_video(root / f"{video.stem}-{s}.mp4", frames[s * FRAMES:(s + 1) * FRAMES])
    for folder in sorted(p for p in permissive.iterdir() if p.is_dir()):
        names = sorted(folder.iterdir())
        for s in range(3):
            _write_frames(root / f"{folder.name}-{s}", [_resize(read_image(p)) for p in names[12 * s:12 * s + FRAMES]])


def _texture(seed: int, size=(H + 40, W + 40)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (size[0] // 4, size[1] // 4, 3), dtype=np.uint8)
    return np.kron(coarse, np.ones((4, 4, 1), np.uint8))


def _moving(seed: int, step: tuple[int, int]) -> list[np.ndarray]:
    """FRAMES crops of a texture, the window moving by ``step`` (dx, dy) px per frame (content moves by -step)."""
    tex = _texture(seed)
    return [tex[4 + step[1] * t:4 + step[1] * t + H, 4 + step[0] * t:4 + step[0] * t + W] for t in range(FRAMES)]


def _synthetic_corpus(root: Path, n: int = 21) -> None:
    for i in range(n):
        frames = _moving(i, (i % 4, (i // 4) % 3))
        if i % 7 == 6:
            _write_frames(root / f"synthetic-{i:02d}", frames)
        else:
            _write_video(root / f"synthetic-{i:02d}.mp4", frames)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    """The folder of clips: the real footage cut down when it is there, else synthetic clips."""
    root = tmp_path_factory.mktemp("corpus")
    if (FOOTAGE / "permissive").is_dir():
        _footage_corpus(root)
    else:
        _synthetic_corpus(root)
    _add_broken(root, next(root.glob("*.mp4")))
    return root


@pytest.fixture(scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def estimator():
    import nccflow

    # float32, as the command-line runs these tests compare it with ("auto" is bfloat16 on AVX-512-BF16 CPUs)
    return nccflow.load_estimator("footage-cpu", device="cpu", precision="float32")


@pytest.fixture(scope="module")
def reference(corpus, tmp_path_factory, one_thread, estimator):
    """The one-process run of the corpus with .flo outputs, and its table by id."""
    out = tmp_path_factory.mktemp("reference") / "out"
    summary = run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator)
    return out, summary, {r["id"]: r for r in read_table(out / "results.csv")}


def _same_rows(a: dict, b: dict, tol: float = 1e-6) -> None:
    for key, kind in COLUMNS.items():
        if key == "seconds":
            continue
        if kind is float and not (math.isnan(a[key]) and math.isnan(b[key])):
            assert abs(a[key] - b[key]) <= tol * max(1.0, abs(a[key])), (a["id"], key, a[key], b[key])
        elif kind is not float:
            assert a[key] == b[key], (a["id"], key, a[key], b[key])


def _same_flows(out_a: Path, out_b: Path, ident: str, tol: float = 1e-6) -> None:
    names = sorted(p.name for p in (out_a / "items" / ident).glob("*.flo"))
    assert names and names == sorted(p.name for p in (out_b / "items" / ident).glob("*.flo")), ident
    for name in names:
        fa, _ = read_flow(out_a / "items" / ident / name)
        fb, _ = read_flow(out_b / "items" / ident / name)
        assert np.abs(fa - fb).max() <= tol, (ident, name)


# ------------------------------------------------------------------------------------------ the table
def test_the_table_has_a_row_per_clip_with_the_broken_files_as_errors(corpus, reference):
    out, summary, rows = reference
    items = corpus_items(corpus)
    assert len(items) >= 23 and summary.items == len(items) and list(rows) == [i.id for i in items]
    assert rows["zero-byte"]["status"] == rows["corrupt"]["status"] == "error"
    for name in ("zero-byte", "corrupt"):
        assert f"{name}.mp4" in rows[name]["error"] and "not a readable video" in rows[name]["error"]
        assert rows[name]["pairs"] == 0 and rows[name]["outputs"] == 0 and math.isnan(rows[name]["motion_mean"])
    good = [r for r in rows.values() if r["status"] == "ok"]
    assert len(good) == len(items) - 2 >= 21 and summary.errors == 2 and summary.done == len(good)
    for r in good:
        assert (r["frames"], r["pairs"], r["height"], r["width"], r["outputs"]) == (FRAMES, FRAMES - 1, H, W, 2)
        # the motion figures are those of the written flows: mean exactly, the 95th percentile to 1/64 px
        flows = [read_flow(p)[0] for p in sorted((out / "items" / r["id"]).glob("*.flo"))]
        mag = np.concatenate([np.linalg.norm(f, axis=-1).ravel() for f in flows]).astype(np.float64)
        assert r["motion_mean"] == pytest.approx(mag.mean(), rel=1e-5, abs=1e-6)
        assert abs(r["motion_p95"] - np.percentile(mag, 95)) <= 1 / 64
        for key in ("census", "photo", "fb", "occluded", "crossings", "blocked"):
            assert math.isfinite(r[key]), (r["id"], key)
        assert 0 <= r["occluded"] <= 1 and r["seconds"] > 0
    assert max(r["motion_mean"] for r in good) > 0.5  # the clips move
    pq = pytest.importorskip("pyarrow.parquet")
    table = pq.read_table(out / "results.parquet").to_pylist()
    for a, b in zip(table, rows.values()):
        _same_rows({k: (math.nan if v is None else v) for k, v in a.items()}, b, tol=0)


def test_the_corpus_is_the_real_footage_when_it_is_there(corpus, reference):
    if not (FOOTAGE / "permissive").is_dir():
        pytest.skip(f"real footage not found at {FOOTAGE}")
    _, _, rows = reference
    assert {"udacity-city-0", "sintel-trailer-2", "davis-tennis-1", "sam2-bedroom-0"} <= set(rows)
    # the dashcam in the city moves (README: ~14 px/frame at 1280x720, here 11.4x smaller), the bedroom barely
    assert rows["udacity-city-0"]["motion_p95"] > rows["sam2-bedroom-0"]["motion_p95"]


def test_a_rerun_skips_what_is_finished_and_redoes_what_was_damaged(corpus, reference, tmp_path, one_thread,
                                                                     estimator):
    out = tmp_path / "out"
    shutil.copytree(reference[0], out)
    again = run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator, retry_errors=False)
    assert (again.skipped, again.done, again.pairs) == (again.items, 0, 0)
    ids = [r["id"] for r in reference[2].values() if r["status"] == "ok"]
    truncated, unmarked, removed = ids[0], ids[1], ids[2]
    flo = out / "items" / truncated / "000001.flo"
    flo.write_bytes(flo.read_bytes()[:-8])
    (out / "items" / unmarked / "done.json").unlink()
    (out / "items" / removed / "000000.flo").unlink()
    again = run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator, retry_errors=False)
    assert again.done == 3 and again.skipped == again.items - 3 and again.pairs == 3 * (FRAMES - 1)
    rows = {r["id"]: r for r in read_table(out / "results.csv")}
    for ident in (truncated, unmarked, removed):
        _same_rows(rows[ident], reference[2][ident])
        _same_flows(out, reference[0], ident)
    # same size, other bytes: only --verify (the sha256 of every output) notices
    flo = out / "items" / ids[3] / "000000.flo"
    flo.write_bytes(flo.read_bytes()[:-4] + b"\0\0\0\0")
    assert run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator, retry_errors=False).done == 0
    assert run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator, verify=True,
                      retry_errors=False).done == 1
    # a failed clip is retried by a rerun (issue 38: an error may be the environment's); with retry_errors=False
    # it is kept unless its file changed
    retried = run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator)
    assert retried.done == 0 and retried.skipped == retried.items - 2 and retried.errors == 2
    kept = run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator, retry_errors=False)
    assert kept.skipped == kept.items and kept.errors == 2
    broken = corpus / "zero-byte.mp4"
    before = broken.stat()
    os.utime(broken, ns=(before.st_atime_ns, before.st_mtime_ns + 1_000_000))
    try:
        redone = run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator, retry_errors=False)
        assert redone.skipped == redone.items - 1 and redone.errors == 2
    finally:
        os.utime(broken, ns=(before.st_atime_ns, before.st_mtime_ns))


# ------------------------------------------------------------------------------------------ kill -9
def _markers(out: Path) -> dict[str, dict]:
    found = {}
    for p in (out / "items").glob("*/done.json"):
        found[p.parent.name] = json.loads(p.read_text())  # every marker is whole: written atomically
    return found


def test_kill_9_loses_at_most_the_clip_in_flight(corpus, reference, tmp_path, one_thread, estimator):
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "src")}
    cmd = [sys.executable, "-m", "nccflow", "corpus", str(corpus), "--out", str(out), "--format", "flo",
           "--precision", "float32", "--no-progress"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "items").is_dir() and len(list((out / "items").glob("*/done.json"))) >= 4:
                break
            time.sleep(0.01)
        time.sleep(0.02)  # into the next clip
        assert proc.poll() is None, f"the run ended before it was killed: {proc.stderr.read().decode()[-2000:]}"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    markers = _markers(out)
    items = corpus_items(corpus)
    assert 4 <= len(markers) < len(items)
    for ident, marker in markers.items():  # a marker is written after its outputs: they are all there, whole
        for name, meta in marker["files"].items():
            assert (out / "items" / ident / name).stat().st_size == meta["size"]
    in_flight = [p.name for p in (out / "items").iterdir() if not (p / "done.json").exists()]
    assert len(in_flight) <= 1
    rerun = run_corpus(corpus, out, formats=["flo"], progress=False, estimator=estimator, retry_errors=False)
    assert rerun.skipped == len(markers) and rerun.skipped + rerun.done + 2 >= rerun.items
    assert not list(out.rglob("*.tmp")) and not (out / ".nccflow.lock").exists()
    rows = {r["id"]: r for r in read_table(out / "results.csv")}
    assert list(rows) == list(reference[2])
    for ident, row in rows.items():
        _same_rows(row, reference[2][ident])
        if row["status"] == "ok":
            _same_flows(out, reference[0], ident, tol=0)


# ------------------------------------------------------------------------------------------ Ray
def _killing_class(flags: Path, once: str, always: str):
    """A FlowStatistics whose worker kills itself (SIGKILL) on the first try of ``once`` and every try of
    ``always``; each try is counted in ``flags/<id>``. Defined in a function so that Ray ships it by value."""

    class KillingStatistics(FlowStatistics):
        def process(self, item):
            if item.id in (once, always) and self.finished(item) is None:
                with open(flags / item.id, "a") as f:
                    f.write("try\n")
                tries = len((flags / item.id).read_text().split())
                if item.id == always or tries == 1:
                    os.kill(os.getpid(), signal.SIGKILL)
            return super().process(item)

    return KillingStatistics


def test_ray_gives_the_one_process_table_and_retries_a_killed_worker_once(corpus, reference, tmp_path, one_thread,
                                                                           capsys):
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.data")
    ids = [r["id"] for r in reference[2].values() if r["status"] == "ok"]
    once, always = ids[1], ids[4]
    flags = tmp_path / "flags"
    flags.mkdir()
    out = tmp_path / "out"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        summary = run_corpus(corpus, out, formats=["flo"], progress=False, ray=True,
                             fn=_killing_class(flags, once, always))
        first = read_table(out / "results.csv")
        # the command on the running instance, retrying the lost clip: that clip is computed, nothing else
        assert main(["corpus", str(corpus), "--out", str(out), "--format", "flo", "--precision", "float32",
                     "--no-progress", "--retry-errors", "--ray"]) == 0
    finally:
        ray.shutdown()
    said = capsys.readouterr().out
    assert f"{len(first)} clip(s): 1 done now, {len(first) - 3} finished earlier, 2 with errors" in said, \
        [line for line in said.splitlines() if "clip(s)" in line or "error" in line]
    assert (flags / once).read_text().split() == ["try", "try"]  # killed once, done on the retry
    assert (flags / always).read_text().split() == ["try", "try"]  # killed twice: given up, not tried forever
    rows = {r["id"]: r for r in first}
    assert list(rows) == list(reference[2]) and summary.errors == 3
    assert rows[always]["status"] == "error" and "died twice" in rows[always]["error"]
    for ident, row in {**rows, always: {r["id"]: r for r in read_table(out / "results.csv")}[always]}.items():
        _same_rows(row, reference[2][ident])
        if row["status"] == "ok":
            _same_flows(out, reference[0], ident)


# ------------------------------------------------------------------------------------------ the command
@pytest.fixture
def small(tmp_path) -> Path:
    """Four synthetic clips (one a folder of frames), a zero-byte video and a stray file."""
    root = tmp_path / "clips"
    root.mkdir()
    for i in range(3):
        _write_video(root / f"clip{i}.mp4", _moving(i, (i + 1, 0)))
    _write_frames(root / "frames", _moving(7, (0, 2)))
    (root / "empty.mp4").write_bytes(b"")
    (root / "notes.txt").write_text("not a clip\n")
    return root


def test_the_command_over_a_folder_a_manifest_and_a_glob(small, tmp_path, capsys, one_thread):
    out = tmp_path / "out"
    assert main(["corpus", str(small), "--out", str(out), "--format", "flo,color", "--occlusion", "--no-progress",
                 "--batch-size", "1"]) == 0
    said = capsys.readouterr().out
    assert "5 clip(s): 4 done now, 0 finished earlier, 1 with errors" in said and "empty.mp4" in said
    rows = read_table(out / "results.csv")
    assert [r["id"] for r in rows] == ["clip0", "clip1", "clip2", "empty", "frames"]
    assert sorted(p.name for p in (out / "items" / "clip0").iterdir()) == [
        ".nccflow-outputs.jsonl", "000000.flo", "000000_flow.png", "000000_visible.png", "000001.flo", "000001_flow.png",
        "000001_visible.png", "done.json"]
    # the window moves 1, 2, 3 px right per frame: the flows say so
    means = [r["motion_mean"] for r in rows[:3]]
    assert means == sorted(means) and means[2] > means[0] + 1
    assert main(["corpus", str(small), "--out", str(out), "--format", "flo,color", "--occlusion",
                 "--no-progress"]) == 0
    # the broken clip is retried (issue 38), the others skipped
    assert "0 done now, 4 finished earlier, 1 with errors" in capsys.readouterr().out
    # a manifest: relative paths, a missing file (a row, not the end of the run), ids from a CSV column
    (small / "list.txt").write_text("# my clips\nclip1.mp4\n\nframes\nmissing.mp4\n")
    assert main(["corpus", str(small / "list.txt"), "--out", str(tmp_path / "m"), "--no-progress"]) == 0
    settings = json.loads((out / "corpus.json").read_text())["settings"]
    assert settings["refine"] is True and settings["max_side"] == 384, settings  # footage-cpu's default
    assert settings["classical"] == ["dis", "homography"] and settings["colour_weight"] == 0.03, settings
    assert settings["homography_margins"] == [0.4, 0.15], settings
    assert main(["corpus", str(small / "list.txt"), "--out", str(tmp_path / "n"), "--no-progress", "--no-refine",
                 "--classical", "none", "--colour-weight", "0", "--homography-margins", "0,0"]) == 0
    settings = json.loads((tmp_path / "n" / "corpus.json").read_text())["settings"]
    assert settings["refine"] is False and settings["classical"] == [] and settings["colour_weight"] == 0, settings
    assert settings["homography_margins"] == [0.0, 0.0], settings
    rows = read_table(tmp_path / "m" / "results.csv")
    assert [r["id"] for r in rows] == ["clip1", "frames", "missing"]
    assert rows[2]["status"] == "error" and "no such video" in rows[2]["error"] and rows[0]["outputs"] == 0
    (small / "list.csv").write_text("id,path\nfirst,clip0.mp4\nsecond,clip2.mp4\n")
    assert [i.id for i in corpus_items(small / "list.csv")] == ["first", "second"]
    assert [i.id for i in corpus_items(f"{small}/clip*.mp4")] == ["clip0", "clip1", "clip2"]


def test_mistakes_are_one_line_naming_the_argument(small, tmp_path, capsys):
    cases = [
        ([str(tmp_path / "nowhere")], "nowhere: no such folder, manifest or video"),
        ([f"{tmp_path}/*.webm"], "matches no file or folder"),
        ([str(tmp_path / "empty.txt")], "empty.txt: the manifest lists no clips"),
        ([str(tmp_path / "bad.csv")], "bad.csv: a CSV manifest needs a header row with a 'path' column"),
        ([str(small), "--format", "none,flo"], "argument --format: 'none' cannot be combined with flo"),
        ([str(small), "--max-frames", "2", "--stride", "2"], "argument --max-frames"),
    ]
    (tmp_path / "empty.txt").write_text("# nothing\n")
    (tmp_path / "bad.csv").write_text("file\nclip0.mp4\n")
    for args, message in cases:
        assert main(["corpus", *args, "--out", str(tmp_path / "o"), "--no-progress"]) == 2, args
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (args, err)
    for flag, value, message in (("--colour-weight", "-1", "expected a number from 0 to 1000, got '-1'"),
                                 ("--classical", "sift", "expected 'none' or distinct names from dis, homography "
                                                         "separated by commas, got 'sift'"),
                                 ("--classical", "dis,dis", "got 'dis,dis'"), ("--classical", "none,dis", "got"),
                                 ("--classical", "homography", "needs 'dis' too (dis,homography), got 'homography'"),
                                 ("--classical", ",", "got ','"),
                                 ("--homography-margins", "0.4", "expected two numbers in [0, 1) as D,N"),
                                 ("--homography-margins", "0.4,1", "got '0.4,1'"),
                                 ("--homography-margins", "a,b", "got 'a,b'")):
        with pytest.raises(SystemExit) as done:  # refused by argparse, before any work
            main(["corpus", str(small), flag, value, "--out", str(tmp_path / "o"), "--no-progress"])
        err = capsys.readouterr().err
        assert done.value.code == 2 and f"argument {flag}: " in err and message in err, err
        assert err.count("\n") == 1, err


def test_an_output_folder_holding_other_settings_or_other_files_is_refused(small, tmp_path, capsys, one_thread):
    out = tmp_path / "out"
    assert main(["corpus", f"{small}/clip0.mp4", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["corpus", f"{small}/clip0.mp4", "--out", str(out), "--format", "flo", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "holds a corpus run with other settings (formats)" in err and "--overwrite" in err
    assert main(["corpus", f"{small}/clip0.mp4", "--out", str(out), "--format", "flo", "--no-progress",
                 "--overwrite"]) == 0
    assert "1 done now" in capsys.readouterr().out and (out / "items" / "clip0" / "000000.flo").is_file()
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "mine.txt").write_text("keep")
    assert main(["corpus", str(small), "--out", str(tmp_path / "other"), "--no-progress"]) == 2
    assert "not a corpus run's folder" in capsys.readouterr().err


def test_ids_are_unique_and_the_callable_class_takes_ray_batches(small, tmp_path, one_thread, estimator):
    (small / "clip0.mov").write_bytes((small / "clip0.mp4").read_bytes())
    ids = [i.id for i in corpus_items(small)]
    assert len(set(ids)) == len(ids) and sum(i.startswith("clip0-") for i in ids) == 2
    stats = FlowStatistics(tmp_path / "out", estimator=estimator, label_free=False)
    batch = stats({"id": np.array(["a", "b"], dtype=object),
                   "path": np.array([str(small / "clip1.mp4"), str(small / "empty.mp4")], dtype=object)})
    assert set(batch) == set(COLUMNS) and list(batch["status"]) == ["ok", "error"]
    assert batch["pairs"].dtype == np.int64 and batch["pairs"].tolist() == [FRAMES - 1, 0]
    assert math.isnan(batch["census"][0]) and batch["motion_mean"][0] > 0.5  # no label-free figures asked
    assert stats.finished(CorpusItem("a", str(small / "clip1.mp4")))["pairs"] == FRAMES - 1


def _binned(values: np.ndarray) -> np.ndarray:
    return np.bincount(np.minimum((values * 64).astype(int), 64 * 2048 - 1), minlength=64 * 2048)


def test_the_95th_percentile_from_the_histogram_is_within_a_bin():
    rng = np.random.default_rng(0)
    for values in (rng.uniform(0, 0.01, 50), np.array([5.0]), rng.normal(40, 1, 999), rng.uniform(3000, 4000, 9)):
        assert abs(_quantile(_binned(values), len(values), 0.95) - min(np.percentile(values, 95), 2048)) <= 1 / 64
    # a smooth distribution of many values: interpolation within the bin does much better than the bin's width
    values = rng.gamma(2.0, 3.0, 10**6)
    assert abs(_quantile(_binned(values), len(values), 0.95) - np.percentile(values, 95)) <= 1 / 256

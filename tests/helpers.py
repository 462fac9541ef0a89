"""Test data written the way other tools write it, and real processes driven as a user would."""

import signal
import time

import numpy as np


def write_moving_bar_video(path, frames: int, step: int = 4, size=(48, 64)) -> None:
    """An MPEG-4 video (PyAV) of a white bar moving right by ``step`` px per frame."""
    import av

    h, w = size
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for t in range(frames):
            frame = np.zeros((h, w, 3), np.uint8)
            frame[:, 10 + step * t:20 + step * t] = 255
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_moving_frames(folder, count: int, size=(48, 64), seed: int = 0, step: int = 2):
    """A folder of ``count`` PNG frames of a random texture moving right by ``step`` px per frame; returns it."""
    from nccflow.core.io import write_image

    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    base = (np.random.default_rng(seed).random((h, w + step * count, 3)) * 255).astype(np.uint8)
    for t in range(count):
        write_image(folder / f"f_{t:03d}.png", np.ascontiguousarray(base[:, step * t:step * t + w]))
    return folder


def terminate_when(proc, ready, timeout=120):
    """Send SIGTERM to ``proc`` once ``ready()`` holds; its exit code, stdout and stderr (killed if it hangs)."""
    try:
        wait_for(ready, proc, timeout=timeout)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        # communicate, not wait: it reads both pipes while it waits, so output the test has not read yet cannot
        # fill a pipe and stall the exit it is waiting for
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    return proc.returncode, out, err


def wait_for(predicate, proc, timeout=120):
    """Wait until ``predicate()`` holds while ``proc`` runs; fails (with its stderr) if it ended first."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None and not predicate():
        time.sleep(0.01)
    assert proc.poll() is None, proc.communicate()[1][-3000:]

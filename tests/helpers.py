"""Test data written the way other tools write it."""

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

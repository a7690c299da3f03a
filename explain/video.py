"""Video files: H.264 MP4 written through PyAV, and read back.

PyAV (`av` on PyPI) bundles FFmpeg with libx264, so the MP4s are H.264 (yuv420p), which
browsers play; opencv-python-headless's FFmpeg has no software H.264 encoder (only mp4v, MPEG-4
Part 2, which Chromium refuses with MEDIA_ERR_SRC_NOT_SUPPORTED). Frames are RGB uint8 [H, W, 3]
with even H and W (4:2:0 chroma halves both).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

# Tried in order: the first that this FFmpeg build has is used (`mpeg4` is the last resort: a
# valid MP4 that players other than browsers open).
H264_ENCODERS = ("libx264", "libopenh264", "h264")
FALLBACK_ENCODER = "mpeg4"


def pick_encoder() -> str:
    """The name of the first H.264 encoder this PyAV build has, else `mpeg4`."""
    available = av.codecs_available
    for name in (*H264_ENCODERS, FALLBACK_ENCODER):
        if name in available:
            try:
                av.codec.Codec(name, "w")
            except Exception:  # listed but not an encoder here
                continue
            return name
    raise RuntimeError(f"this PyAV build has none of the encoders {H264_ENCODERS} or "
                       f"{FALLBACK_ENCODER!r}")


class Mp4Writer:
    """Appends RGB frames to an MP4 file; `close()` finishes it (a context manager too).

        with Mp4Writer(path, width, height, fps) as w:
            for frame in frames:
                w.write(frame)
    """

    def __init__(self, path: str | Path, width: int, height: int, fps: float = 30.0,
                 crf: int = 23, threads: int = 1) -> None:
        if width % 2 or height % 2:
            raise ValueError(f"frame size {width}x{height}: H.264 4:2:0 needs even sides")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.width, self.height = int(width), int(height)
        self.codec = pick_encoder()
        # faststart: the index at the front, so a browser can start before the whole file loads
        self._container = av.open(str(self.path), mode="w", options={"movflags": "+faststart"})
        options = {"crf": str(crf), "preset": "veryfast"} if self.codec == "libx264" else {}
        self._stream = self._container.add_stream(self.codec, rate=Fraction(fps).limit_denominator(1000),
                                                  options=options)
        self._stream.width, self._stream.height = self.width, self.height
        self._stream.pix_fmt = "yuv420p"
        self._stream.thread_count = int(threads)  # the cores are shared: one, like torch's
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        """One RGB uint8 [height, width, 3] frame."""
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise ValueError(f"frame {frame.shape} {frame.dtype}: expected uint8 "
                             f"[{self.height}, {self.width}, 3]")
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is None:
            return
        for packet in self._stream.encode():  # flush the encoder's delayed frames
            self._container.mux(packet)
        self._container.close()
        self._container = None

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class VideoInfo:
    """What a video file holds, read back by decoding it."""

    codec: str  # e.g. "h264"
    width: int
    height: int
    frames: int  # decoded frames
    fps: float
    duration_s: float


def read_video(path: str | Path, keep: tuple[int, ...] = ()) -> tuple[VideoInfo, dict[int, np.ndarray]]:
    """Decode every frame of path; (info, {index: RGB uint8 frame} for the indices in keep)."""
    kept: dict[int, np.ndarray] = {}
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        n = 0
        for frame in c.decode(stream):
            if n in keep:
                kept[n] = frame.to_ndarray(format="rgb24")
            n += 1
        fps = float(stream.average_rate or 0)
        info = VideoInfo(codec=stream.codec_context.name, width=stream.width,
                         height=stream.height, frames=n, fps=fps,
                         duration_s=n / fps if fps else float("nan"))
    return info, kept

"""Video input through PyAV: probe a file, iterate grayscale frames, read the audio track.

Clock convention (see docs/campaign-format.md): a camera's clock ``tau`` is 0 at the
start of exposure of its first *decoded* video frame; frame ``k`` starts at its
presentation time stamp relative to the first frame's (:func:`frame_start_times_s`;
``k / fps`` only for a constant frame rate without drops). Audio timing is taken from the container's time stamps of the
decoded audio frames (AAC encoder priming samples are hidden by the MP4 edit list
and so never appear in the decoded samples), expressed relative to the first
decoded video frame's presentation time stamp.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np

from shakecam.errors import VideoError

log = logging.getLogger(__name__)

#: Container formats whose per-stream frame count (``nb_frames``, from the sample
#: table) is exact, so that ``probe_video`` need not demux the file to count.
_FORMATS_WITH_EXACT_FRAME_COUNT = ("mov", "mp4")


@dataclass(frozen=True)
class VideoInfo:
    """What a video file contains.

    Attributes
    ----------
    path : Path
        The file.
    fps : float
        Average frame rate of the video stream, frames/s.
    fps_fraction : Fraction
        The same rate exactly, from the stream's ``average_rate`` (e.g. 60000/1001).
    n_frames : int
        Exact number of video frames.
    width, height : int
        Frame size, px.
    duration_s : float
        Container duration, s (NaN when unknown).
    has_audio : bool
        Whether the file has an audio stream.
    audio_rate_hz : int or None
        Audio sample rate, Hz.
    audio_channels : int or None
        Number of audio channels.
    video_start_s : float
        Presentation time of the first decoded video frame on the container's
        time line, s.
    audio_start_s : float or None
        Time of the first decoded audio sample relative to the first decoded video
        frame, s (the same quantity as ``read_audio(path).start_s``).
    """

    path: Path
    fps: float
    fps_fraction: Fraction
    n_frames: int
    width: int
    height: int
    duration_s: float
    has_audio: bool
    audio_rate_hz: int | None
    audio_channels: int | None
    video_start_s: float
    audio_start_s: float | None


@dataclass(frozen=True)
class AudioTrack:
    """A camera's audio track, mono.

    Attributes
    ----------
    samples : np.ndarray
        (N,) float32, mean of the channels, full scale = 1.0.
    rate_hz : int
        Sample rate, Hz.
    start_s : float
        Time of ``samples[0]`` on the camera's clock, s: relative to the first
        decoded video frame's presentation time stamp.
    """

    samples: np.ndarray
    rate_hz: int
    start_s: float


def _open(path: str | Path):
    """Open ``path`` with PyAV, turning every failure into a :class:`VideoError`."""
    path = Path(path)
    if not path.exists():
        raise VideoError(path, None, "file not found")
    if not path.is_file():
        raise VideoError(path, None, "not a regular file")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, UnicodeDecodeError, ValueError) as exc:
        raise VideoError(path, None, f"not a readable video file ({exc})") from exc
    return container


def _video_stream(container, path: Path):
    if not container.streams.video:
        container.close()
        raise VideoError(path, "video stream", "the file has no video stream")
    return container.streams.video[0]


def _fps_fraction(stream, path: Path) -> Fraction:
    rate = stream.average_rate or stream.base_rate or stream.guessed_rate
    if rate is None or rate <= 0:
        raise VideoError(path, "video stream", "frame rate unknown")
    return Fraction(rate)


def _first_frame_time_s(container, stream) -> float | None:
    """Presentation time (s) of the first frame decoded from ``stream``, or None."""
    container.seek(0)
    try:
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            return float(frame.pts * frame.time_base)
    except av.error.FFmpegError:
        return None
    return None


def _count_packets(container, stream) -> int:
    container.seek(0)
    n = 0
    for packet in container.demux(stream):
        if packet.size > 0:  # the demuxer's final flush packet is empty
            n += 1
    return n


def probe_video(path: str | Path) -> VideoInfo:
    """Describe a video file without decoding it (except its first frames).

    Parameters
    ----------
    path : str or Path
        MP4/MOV or any FFmpeg-readable file with a video stream.

    Returns
    -------
    VideoInfo

    Raises
    ------
    VideoError
        Missing file, not a video file, no video stream.
    """
    path = Path(path)
    container = _open(path)
    try:
        vstream = _video_stream(container, path)
        fps_fraction = _fps_fraction(vstream, path)
        fmt_names = set(container.format.name.split(","))
        if vstream.frames > 0 and fmt_names & set(_FORMATS_WITH_EXACT_FRAME_COUNT):
            n_frames = int(vstream.frames)
        else:
            n_frames = _count_packets(container, vstream)
        if n_frames <= 0:
            raise VideoError(path, "video stream", "contains no frames")
        duration_s = container.duration / 1e6 if container.duration else float("nan")
        video_start_s = _first_frame_time_s(container, vstream)
        if video_start_s is None:
            raise VideoError(path, "video stream", "no frame could be decoded")
        has_audio = bool(container.streams.audio)
        audio_rate_hz = audio_channels = audio_start_s = None
        if has_audio:
            astream = container.streams.audio[0]
            audio_rate_hz = int(astream.codec_context.sample_rate)
            audio_channels = int(astream.codec_context.channels)
            first_audio_s = _first_frame_time_s(container, astream)
            if first_audio_s is not None:
                audio_start_s = first_audio_s - video_start_s
        info = VideoInfo(
            path=path,
            fps=float(fps_fraction),
            fps_fraction=fps_fraction,
            n_frames=n_frames,
            width=int(vstream.codec_context.width),
            height=int(vstream.codec_context.height),
            duration_s=float(duration_s),
            has_audio=has_audio,
            audio_rate_hz=audio_rate_hz,
            audio_channels=audio_channels,
            video_start_s=video_start_s,
            audio_start_s=audio_start_s,
        )
    finally:
        container.close()
    log.debug("probed %s: %s", path, info)
    return info


def frame_start_times_s(path: str | Path) -> tuple[np.ndarray, float]:
    """Each frame's presentation time relative to the first frame's, from the container (s).

    The time line of a phone's or action camera's file: a variable frame rate or a dropped
    frame shows here, never in ``k / fps``. Read by demuxing alone (no decoding); the packets'
    time stamps, sorted, are the decoded frames' in display order. Exact in the stream's
    rational time base until the final conversion to float.

    Returns
    -------
    times : (N,) float64
        N = the number of frames, ``[0] == 0``, strictly increasing, s.
    tick_s : float
        The time base: the resolution of the time stamps, s.

    Raises
    ------
    VideoError
        No video stream, packets without time stamps, or two frames with one time stamp.
    """
    path = Path(path)
    container = _open(path)
    try:
        stream = _video_stream(container, path)
        if stream.time_base is None:
            raise VideoError(path, "video stream", "no time base: frame times unknown")
        pts = [p.pts for p in container.demux(stream) if p.size > 0]
        if any(t is None for t in pts):
            raise VideoError(path, "video stream", "packets without presentation time stamps")
        pts = np.sort(np.asarray(pts, dtype=np.int64))
        if len(pts) and np.any(np.diff(pts) <= 0):
            raise VideoError(path, "video stream", "two frames share a presentation time stamp")
        tb = Fraction(stream.time_base)
        return np.array([float((int(t) - int(pts[0])) * tb) for t in pts], dtype=np.float64), float(tb)
    finally:
        container.close()


#: a frame interval longer than this many nominal frame periods is a dropped frame (a variable
#: frame rate moves frames by a fraction of a period; a drop leaves a whole period out)
DROP_INTERVAL_PERIODS = 1.5


def frame_timing_facts(frame_start_s: np.ndarray, fps: float) -> dict:
    """What the frame times say about the camera: dropped frames, a variable frame rate.

    Returns ``{"n_dropped_frames", "dropped_after_frames" (indices of the frames after which
    frames are missing), "frame_interval_min_s", "frame_interval_max_s", "variable_frame_rate"}``;
    the frame rate is variable when an interval that is no drop differs from the nominal period
    by more than 1 % (a container's rounding of time stamps stays far below that)."""
    dt = np.diff(np.asarray(frame_start_s, float))
    period = 1.0 / float(fps)
    if dt.size == 0:
        return {"n_dropped_frames": 0, "dropped_after_frames": [], "frame_interval_min_s": None,
                "frame_interval_max_s": None, "variable_frame_rate": False}
    drop = dt > DROP_INTERVAL_PERIODS * period
    n_missing = np.rint(dt[drop] / period).astype(int) - 1
    kept = dt[~drop]
    return {"n_dropped_frames": int(n_missing.sum()),
            "dropped_after_frames": [int(k) for k in np.flatnonzero(drop)],
            "frame_interval_min_s": float(dt.min()), "frame_interval_max_s": float(dt.max()),
            "variable_frame_rate": bool(kept.size and np.max(np.abs(kept - period)) > 0.01 * period)}


#: 8-bit planar YUV formats whose gray image is a function of the luma plane alone (the
#: camera formats of H.264 / H.265 files), converted through a lookup table.
_LUT_GRAY_FORMATS = ("yuv420p", "yuvj420p")


class _GrayConverter:
    """Decoded frame -> (H, W) uint8 gray, bit-identical to ``frame.to_ndarray(format="gray")``.

    libswscale's gray conversion of limited-range luma (16-235 -> 0-255) costs 4-8 ms per
    1080p frame, a third of decoding; it is a per-pixel function of the luma byte, so for
    the formats in :data:`_LUT_GRAY_FORMATS` its table is taken once per stream from a ramp
    frame of the same format, range and width (through swscale itself) and applied with
    ``cv2.LUT`` (~0.5 ms). The first frame of each kind is converted both ways and compared;
    any difference, or another format, falls back to ``to_ndarray``.
    """

    def __init__(self):
        self._kind = None
        self._lut = None

    def __call__(self, frame) -> np.ndarray:
        kind = (frame.format.name, frame.color_range, frame.width, frame.height)
        if kind != self._kind:
            self._kind, self._lut = kind, self._table(frame)
        if self._lut is None:
            return frame.to_ndarray(format="gray")
        return cv2.LUT(self._luma(frame), self._lut)

    @staticmethod
    def _luma(frame) -> np.ndarray:
        plane = frame.planes[0]
        return np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[: frame.height, : frame.width]

    def _table(self, frame) -> np.ndarray | None:
        if frame.format.name not in _LUT_GRAY_FORMATS or frame.width < 16 or frame.height < 2:
            return None
        rows = -(-256 // frame.width) + 1
        rows += rows % 2
        ramp = np.full((rows * 3 // 2, frame.width), 128, np.uint8)
        ramp[:rows] = (np.arange(rows * frame.width) % 256).reshape(rows, frame.width)
        probe = av.VideoFrame.from_ndarray(ramp, format="yuv420p")
        probe.color_range = frame.color_range
        if frame.format.name != "yuv420p":
            probe = probe.reformat(format=frame.format.name)
        lut = np.ascontiguousarray(probe.to_ndarray(format="gray").reshape(-1)[:256])
        if not np.array_equal(cv2.LUT(self._luma(frame), lut), frame.to_ndarray(format="gray")):
            log.debug("gray conversion of %s frames is not a table of luma: to_ndarray", frame.format.name)
            return None
        return lut


def iter_gray_frames(
    path: str | Path, start_frame: int = 0, stop_frame: int | None = None
) -> Iterator[tuple[int, np.ndarray]]:
    """Decode the video's frames as 8-bit luma images.

    Frame index ``k`` counts decoded frames from the first one. Its time on the camera's
    clock is the container's (:func:`frame_start_times_s`), not ``k / fps``.

    Parameters
    ----------
    path : str or Path
        Video file.
    start_frame : int
        First frame index yielded (earlier frames are decoded and skipped).
    stop_frame : int or None
        Stop before this frame index; None for the end of the video.

    Yields
    ------
    k : int
        Frame index.
    gray : np.ndarray
        (H, W) uint8, the luma plane (a fresh array per frame).

    Raises
    ------
    VideoError
        Missing file, not a video, no video stream, a decoding failure.
    """
    if start_frame < 0:
        raise ValueError(f"start_frame must be >= 0, got {start_frame}")
    to_gray = _GrayConverter()
    with contextlib.closing(_decoded_frames(path)) as frames:
        for k, frame in frames:
            if stop_frame is not None and k >= stop_frame:
                break
            if k >= start_frame:
                yield k, to_gray(frame)


def iter_gray_frames_at(path: str | Path, wanted: set[int]) -> Iterator[tuple[int, np.ndarray]]:
    """Like :func:`iter_gray_frames`, for the frames in ``wanted`` only, in order.

    Every frame up to the last wanted one is decoded (H.264 references), but the conversion to
    gray, the costly part, is done only for the wanted ones (the restore step's misses, the
    exposure estimate's fastest tags).
    """
    if not wanted:
        return
    last = max(wanted)
    to_gray = _GrayConverter()
    with contextlib.closing(_decoded_frames(path)) as frames:
        for k, frame in frames:
            if k > last:
                break
            if k in wanted:
                yield k, to_gray(frame)


def _decoded_frames(path: str | Path) -> Iterator[tuple[int, "av.VideoFrame"]]:
    """Every frame of the video's stream, decoded, with its index (the two iterators' one decoder).

    Raises
    ------
    VideoError
        Missing file, not a video, no video stream, a decoding failure (naming the frame).
    """
    path = Path(path)
    container = _open(path)
    try:
        stream = _video_stream(container, path)
        stream.thread_type = "AUTO"  # FFmpeg's frame threads: decoding overlaps the caller's work
        k = -1
        try:
            for frame in container.decode(stream):
                k += 1
                yield k, frame
        except av.error.FFmpegError as exc:
            raise VideoError(path, f"frame {k + 1}", f"decoding failed ({exc})") from exc
    finally:
        container.close()


def _audio_frame_to_channels(frame) -> np.ndarray:
    """Decoded audio frame -> (C, n) float32 in [-1, 1]."""
    arr = frame.to_ndarray()
    n_channels = frame.layout.nb_channels
    if not frame.format.is_planar:  # packed: (1, n * C) interleaved
        arr = arr.reshape(-1, n_channels).T
    if arr.dtype == np.uint8:
        arr = (arr.astype(np.float32) - 128.0) / 128.0
    elif np.issubdtype(arr.dtype, np.integer):
        arr = arr.astype(np.float32) / float(np.iinfo(arr.dtype).max + 1)
    return arr.astype(np.float32, copy=False)


def read_audio(path: str | Path) -> AudioTrack:
    """Decode the first audio stream to a mono float32 signal.

    Parameters
    ----------
    path : str or Path
        Video file with an audio stream.

    Returns
    -------
    AudioTrack
        ``samples`` (N,) float32 mean of the channels, ``rate_hz``, and ``start_s``:
        the time of the first decoded sample relative to the first decoded video
        frame, from the container time stamps (the decoded frames' pts).

    Raises
    ------
    VideoError
        Missing file, not a video, no audio stream, a decoding failure.
    """
    path = Path(path)
    container = _open(path)
    try:
        if not container.streams.audio:
            raise VideoError(path, "audio stream", "the file has no audio track")
        vstream = _video_stream(container, path)
        video_start_s = _first_frame_time_s(container, vstream)
        if video_start_s is None:
            raise VideoError(path, "video stream", "no frame could be decoded")
        astream = container.streams.audio[0]
        container.seek(0)
        chunks: list[np.ndarray] = []
        first_time_s = None
        rate_hz = None
        n_read = 0
        try:
            for frame in container.decode(astream):
                if rate_hz is None:
                    rate_hz = int(frame.sample_rate)
                if frame.pts is not None:
                    t_s = float(frame.pts * frame.time_base)
                    if first_time_s is None:
                        first_time_s = t_s
                    else:
                        expected_s = first_time_s + n_read / rate_hz
                        if abs(t_s - expected_s) > 1.0 / rate_hz:
                            log.warning(
                                "%s: audio discontinuity of %.6f s at sample %d "
                                "(samples kept contiguous)",
                                path, t_s - expected_s, n_read,
                            )
                chunk = _audio_frame_to_channels(frame)
                chunks.append(chunk.mean(axis=0))
                n_read += chunk.shape[1]
        except av.error.FFmpegError as exc:
            raise VideoError(path, "audio stream", f"decoding failed ({exc})") from exc
        if not chunks or rate_hz is None:
            raise VideoError(path, "audio stream", "contains no decodable audio")
        if first_time_s is None:
            raise VideoError(path, "audio stream", "audio frames carry no time stamps")
        samples = np.concatenate(chunks).astype(np.float32, copy=False)
    finally:
        container.close()
    start_s = first_time_s - video_start_s
    log.debug("%s: %d audio samples at %d Hz, start %.6f s", path, samples.size, rate_hz, start_s)
    return AudioTrack(samples=samples, rate_hz=rate_hz, start_s=start_s)

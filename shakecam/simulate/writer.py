"""PyAV: one MP4 per camera with H.264 video and AAC audio, on the camera's clock.

Timing (docs/campaign-format.md, Clocks): frame k has pts ``k`` in the time base
``1 / fps`` (e.g. 1001/60000 s), so its presentation time is ``k / fps``, the
start of its exposure; audio sample j has pts ``j`` in ``1 / 48000`` s. Both
streams start at camera time 0.

AAC priming: FFmpeg's AAC encoder emits 1024 priming samples ahead of the
first real one; the MP4 muxer hides them with an edit list (and the packets'
pts start at -1024), so a decoder that honours the container's timestamps
(FFmpeg/PyAV) returns the first real sample at pts 0.
:func:`audio_alignment_lag_samples` decodes a written file and measures that
lag by cross-correlation against the samples that were written; the simulator
stores the result in truth/scene.json (it is 0 with PyAV 18 / FFmpeg 8).

Determinism: libx264 runs single-threaded with fixed options, so the same
frames give the same bytes; the MP4 carries no creation time.
"""

from __future__ import annotations

import logging
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import scipy.signal

log = logging.getLogger(__name__)

__all__ = ["CameraVideoWriter", "audio_alignment_lag_samples", "copy_without_audio", "X264_OPTIONS"]

#: libx264 settings that keep sensor noise (grain) at a consumer camera's bit rate.
X264_OPTIONS = {"crf": "22", "tune": "grain", "preset": "ultrafast", "threads": "1"}
#: Audio samples per AAC frame.
AAC_FRAME = 1024
#: AAC bit rate (bit/s), mono; a consumer camera's 128-256 kbit/s stereo track.
AAC_BIT_RATE = 160_000


#: the time base of variable-frame-rate files, Hz: MPEG's 90 kHz clock, as phones write
VFR_CLOCK_HZ = 90000


class CameraVideoWriter:
    """Write luma frames and a mono audio track into one MP4, interleaved.

    Parameters
    ----------
    path : str or Path
        Output file (written as given; callers rename it into place).
    width_px, height_px : int
        Frame size (even numbers, yuv420p).
    fps : Fraction
        Exact frame rate, e.g. ``Fraction(60000, 1001)``.
    audio : np.ndarray or None
        (n,) float32 samples in [-1, 1] on the camera's clock (sample 0 at tau = 0);
        None: a file without an audio track (a camera that records no sound).
    audio_rate_hz : int
        Audio sampling rate (Hz), 48000.
    x264_options : dict or None
        libx264 options (default :data:`X264_OPTIONS`).

    Examples
    --------
    >>> with CameraVideoWriter(p, 640, 360, Fraction(30), audio) as w:  # doctest: +SKIP
    ...     w.write(luma)  # (360, 640) uint8, limited range
    """

    def __init__(self, path, width_px: int, height_px: int, fps: Fraction, audio: np.ndarray | None, audio_rate_hz: int = 48000,
                 x264_options: dict | None = None, variable_frame_times: bool = False):
        if width_px % 2 or height_px % 2:
            raise ValueError("yuv420p needs even frame sizes")
        self.path = Path(path)
        self.W, self.H = int(width_px), int(height_px)
        self.fps = Fraction(fps)
        self.audio = None if audio is None else np.asarray(audio, dtype=np.float32)
        self.rate = int(audio_rate_hz)
        self._container = av.open(str(self.path), mode="w", format="mp4", options={"fflags": "+bitexact"})
        self._container.metadata.clear() if hasattr(self._container.metadata, "clear") else None
        vs = self._container.add_stream("libx264", rate=self.fps)
        vs.width, vs.height = self.W, self.H
        vs.pix_fmt = "yuv420p"
        # a phone's file: time stamps in 1/90000 s (MPEG's clock), each frame at its own time
        self.time_base = Fraction(1, VFR_CLOCK_HZ) if variable_frame_times else Fraction(1) / self.fps
        vs.time_base = self.time_base
        if variable_frame_times:  # the encoder reads pts in its own time base: the same one
            vs.codec_context.time_base = self.time_base
        vs.options = dict(x264_options or X264_OPTIONS)
        vs.codec_context.thread_count = 1
        vs.codec_context.color_range = 1  # MPEG / limited range
        self._vs = vs
        self._as = None
        if self.audio is not None:
            aus = self._container.add_stream("aac", rate=self.rate, layout="mono")
            aus.time_base = Fraction(1, self.rate)
            aus.codec_context.bit_rate = AAC_BIT_RATE
            self._as = aus
        self._buf = np.full((self.H * 3 // 2, self.W), 128, np.uint8)
        self._k = 0
        self._a_next = 0

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(flush=exc_type is None)

    def write(self, luma: np.ndarray, time_s: float | None = None) -> None:
        """Append frame k: (H, W) uint8 limited-range luma, at pts k, or at ``time_s`` (camera clock)
        with ``variable_frame_times``; audio up to its end follows."""
        self._buf[: self.H] = luma
        frame = av.VideoFrame.from_ndarray(self._buf, format="yuv420p")
        frame.pts = self._k if time_s is None else int(round(time_s * VFR_CLOCK_HZ))
        frame.color_range = 1
        for pkt in self._vs.encode(frame):
            self._container.mux(pkt)
        self._k += 1
        self._write_audio_until(int(np.ceil(self._k / self.fps * self.rate)))

    def _write_audio_until(self, n_until: int) -> None:
        if self.audio is None:
            return
        n_until = min(n_until, len(self.audio))
        while self._a_next + AAC_FRAME <= n_until or (n_until == len(self.audio) and self._a_next < n_until):
            a, b = self._a_next, min(self._a_next + AAC_FRAME, len(self.audio))
            af = av.AudioFrame.from_ndarray(np.ascontiguousarray(self.audio[a:b])[None, :], format="fltp", layout="mono")
            af.sample_rate = self.rate
            af.pts = a
            af.time_base = Fraction(1, self.rate)
            for pkt in self._as.encode(af):
                self._container.mux(pkt)
            self._a_next = b

    def close(self, flush: bool = True) -> None:
        """Flush both encoders and close the file."""
        if self._container is None:
            return
        try:
            if flush:
                if self.audio is not None:
                    self._write_audio_until(len(self.audio))
                for pkt in self._vs.encode():
                    self._container.mux(pkt)
                if self._as is not None:
                    for pkt in self._as.encode():
                        self._container.mux(pkt)
        finally:
            self._container.close()
            self._container = None
        log.debug("wrote %s: %d frames, %d audio samples", self.path, self._k, 0 if self.audio is None else len(self.audio))


def audio_alignment_lag_samples(path, reference: np.ndarray, max_lag: int = 4096, n_compare: int = 48000) -> dict:
    """Check where a written file's decoded audio puts its samples.

    Decodes the first audio stream, places every decoded frame at its pts
    (container timestamps, time base of the stream), and cross-correlates the
    first ``n_compare`` samples against ``reference`` (what was written).

    Parameters
    ----------
    path : str or Path
        MP4 file.
    reference : np.ndarray
        (n,) samples that were encoded (sample 0 at camera time 0).
    max_lag : int
        Largest lag searched (samples).
    n_compare : int
        Number of samples compared.

    Returns
    -------
    dict
        ``first_pts_s`` (time of the first decoded sample from the container,
        s), ``lag_samples`` (decoded - written; 0 = aligned), ``correlation``
        (normalised peak, ~1 for a faithful decode).
    """
    ref = np.asarray(reference, dtype=np.float64)
    with av.open(str(path)) as c:
        st = c.streams.audio[0]
        rate = st.codec_context.sample_rate
        chunks, first = [], None
        for fr in c.decode(st):
            t0 = float(fr.pts * fr.time_base)
            if first is None:
                first = t0
            chunks.append((int(round(t0 * rate)), fr.to_ndarray().reshape(-1)))
            if chunks[-1][0] > n_compare + 2 * max_lag:
                break
    start = chunks[0][0]
    n = max(s + len(x) for s, x in chunks) - min(start, 0)
    dec = np.zeros(n + max(0, start))
    for s, x in chunks:
        dec[s - min(start, 0) : s - min(start, 0) + len(x)] += x
    # dec[i] is the decoded sample at camera sample index i + off
    off = min(start, 0)
    m = min(n_compare, len(ref) - max_lag)
    r = ref[max_lag : max_lag + m]
    lags = np.arange(-max_lag, max_lag + 1)
    a0 = max_lag - max_lag - off  # index in dec of lag -max_lag
    seg_all = dec[max(a0, 0) : a0 + 2 * max_lag + m]
    if a0 < 0:
        seg_all = np.concatenate([np.zeros(-a0), seg_all])
    if len(seg_all) < 2 * max_lag + m:
        seg_all = np.concatenate([seg_all, np.zeros(2 * max_lag + m - len(seg_all))])
    cc = scipy.signal.correlate(seg_all, r, mode="valid", method="fft")  # (2 max_lag + 1,)
    i = int(np.argmax(cc))
    best_lag = int(lags[i])
    seg = seg_all[i : i + m]
    best = cc[i] / max(np.linalg.norm(seg) * np.linalg.norm(r), 1e-30)
    return {"first_pts_s": float(first), "lag_samples": int(best_lag), "correlation": float(best)}


def copy_without_audio(src, dst) -> None:
    """Copy a video file without its audio track (the video packets remuxed, not re-encoded): a
    simulated camera that recorded no sound, made in a second from one that did."""
    src, dst = Path(src), Path(dst)
    with av.open(str(src)) as inp, av.open(str(dst), mode="w", format="mp4", options={"fflags": "+bitexact"}) as out:
        vin = inp.streams.video[0]
        vout = out.add_stream_from_template(vin)
        for pkt in inp.demux(vin):
            if pkt.dts is None:  # the demuxer's flush packet
                continue
            pkt.stream = vout
            out.mux(pkt)

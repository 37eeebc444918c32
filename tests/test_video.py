"""shakecam.video: probing, frame iteration, audio timing from container time stamps."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
import pytest

from shakecam.errors import VideoError
from shakecam.video import iter_gray_frames, probe_video, read_audio

RATE_HZ = 48000
N_FRAMES = 45
FPS = Fraction(60000, 1001)
CLICK_SAMPLE = 20011  # in the audio as written (before any priming)


def _write_av(path, audio_delay_samples: int | None, channels: int = 2):
    """A 160x120 H.264 clip (frame k has gray level 4 k) with an AAC track holding one click.

    Returns the click's true time relative to the first video frame, s.
    """
    # movie_timescale: the default (1000) rounds an audio start delay written as an
    # empty edit to whole milliseconds
    out = av.open(str(path), "w", options={"movie_timescale": str(RATE_HZ)})
    vs = out.add_stream("libx264", rate=FPS)
    vs.width, vs.height, vs.pix_fmt = 160, 120, "yuv420p"
    vs.options = {"crf": "10", "preset": "ultrafast"}
    layout = "stereo" if channels == 2 else "mono"
    if audio_delay_samples is not None:
        aus = out.add_stream("aac", rate=RATE_HZ)
        aus.layout = layout
    for k in range(N_FRAMES):
        frame = av.VideoFrame.from_ndarray(np.full((120, 160), 4 * k, np.uint8), format="gray")
        frame = frame.reformat(format="yuv420p")
        frame.pts = k
        for p in vs.encode(frame):
            out.mux(p)
    for p in vs.encode():
        out.mux(p)
    if audio_delay_samples is not None:
        n = int(RATE_HZ * N_FRAMES / FPS)
        sig = np.zeros((channels, n), np.float32)
        sig[:, CLICK_SAMPLE] = 0.8
        for i in range(0, n, 1024):
            af = av.AudioFrame.from_ndarray(np.ascontiguousarray(sig[:, i : i + 1024]), format="fltp",
                                            layout=layout)
            af.sample_rate = RATE_HZ
            af.pts = i + audio_delay_samples
            for p in aus.encode(af):
                out.mux(p)
        for p in aus.encode():
            out.mux(p)
    out.close()
    if audio_delay_samples is None:
        return None
    return (CLICK_SAMPLE + audio_delay_samples) / RATE_HZ


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    d = tmp_path_factory.mktemp("video")
    out = {}
    for name, delay in [("av0", 0), ("av_delayed", 4800), ("noaudio", None)]:
        path = d / f"{name}.mp4"
        out[name] = (path, _write_av(path, delay))
    return out


def test_probe(clips):
    path, _ = clips["av0"]
    info = probe_video(path)
    assert info.fps_fraction == FPS
    assert info.fps == pytest.approx(60000 / 1001)
    assert info.n_frames == N_FRAMES
    assert (info.width, info.height) == (160, 120)
    assert info.has_audio and info.audio_rate_hz == RATE_HZ and info.audio_channels == 2
    assert info.video_start_s == 0.0
    assert info.audio_start_s == pytest.approx(0.0, abs=0.5 / RATE_HZ)
    assert info.duration_s == pytest.approx(N_FRAMES / float(FPS), abs=0.05)
    info = probe_video(clips["noaudio"][0])
    assert not info.has_audio and info.audio_rate_hz is None and info.audio_start_s is None


def test_frames_count_order_and_content(clips):
    path, _ = clips["noaudio"]
    frames = list(iter_gray_frames(path))
    assert [k for k, _ in frames] == list(range(N_FRAMES)) == list(range(probe_video(path).n_frames))
    k, gray = frames[10]
    assert gray.shape == (120, 160) and gray.dtype == np.uint8
    assert abs(float(gray.mean()) - 40) < 2  # frame k was written with gray level 4 k
    sub = [k for k, _ in iter_gray_frames(path, start_frame=5, stop_frame=9)]
    assert sub == [5, 6, 7, 8]


@pytest.mark.parametrize("name", ["av0", "av_delayed"])
def test_audio_click_time_from_container_timestamps(clips, name):
    """AAC priming (1024 samples) must not shift the audio; a click comes out at its time."""
    path, click_s = clips[name]
    track = read_audio(path)
    assert track.rate_hz == RATE_HZ and track.samples.dtype == np.float32 and track.samples.ndim == 1
    peak = int(np.argmax(np.abs(track.samples)))
    measured_s = track.start_s + peak / track.rate_hz
    assert abs(measured_s - click_s) <= 1.0 / RATE_HZ
    assert probe_video(path).audio_start_s == pytest.approx(track.start_s, abs=1e-9)
    if name == "av_delayed":
        # the delay shows in start_s (minus the encoder's 1024 priming samples,
        # which in this case are decoded and precede the delayed start)
        assert track.start_s == pytest.approx((4800 - 1024) / RATE_HZ, abs=1.0 / RATE_HZ)


def test_errors_name_the_file(clips, tmp_path):
    missing = tmp_path / "nope.mp4"
    with pytest.raises(VideoError, match="nope.mp4: file not found"):
        probe_video(missing)
    with pytest.raises(VideoError, match="nope.mp4"):
        list(iter_gray_frames(missing))
    text = tmp_path / "notes.mp4"
    text.write_text("not a video at all\n")
    with pytest.raises(VideoError, match="notes.mp4: not a readable video"):
        probe_video(text)
    path, _ = clips["noaudio"]
    with pytest.raises(VideoError, match=r"noaudio.mp4: audio stream: .*no audio"):
        read_audio(path)


def test_audio_only_file_has_no_video_stream(tmp_path):
    path = tmp_path / "audio_only.m4a"
    out = av.open(str(path), "w")
    aus = out.add_stream("aac", rate=RATE_HZ)
    aus.layout = "mono"
    af = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
    af.sample_rate, af.pts = RATE_HZ, 0
    for p in list(aus.encode(af)) + list(aus.encode()):
        out.mux(p)
    out.close()
    with pytest.raises(VideoError, match="audio_only.m4a: video stream: the file has no video stream"):
        probe_video(path)

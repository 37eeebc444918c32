"""Benchmark detect_video's default (tracking, template fit) against decoding alone and a plain detector loop.

Usage::

    .venv/bin/python bench/bench_detect.py [VIDEO ...] [--frames 300] [--ids 0-26] [--repeats 2] [--compare]
    .venv/bin/python bench/bench_detect.py --blur-study

Per video, in interleaved rounds (all share each round's machine load): decoding to gray
alone, both by ``iter_gray_frames`` (detect_video's own decoding: a luma lookup table) and
by PyAV's ``to_ndarray(format="gray")`` (libswscale, what a user writes), the plain loop a
user writes in 10 lines (PyAV decode to gray, pupil-apriltags on every full frame at
quad_decimate 2), and ``detect_video`` with the default config; printed as frames/s and
as ratios default / plain and default / decode (issue 25's goals: >= 2.5x and >= 0.5x).
``--compare`` adds ``subpixel="none"`` and the full-frame strategy, once each.
``--baseline TREE`` adds, to every round, ``detect_video``'s default from the shakecam package
of another checkout (e.g. ``git worktree add --detach /tmp/before <commit>``), timed inside a
subprocess, so that before and after share each round's load.

Without VIDEO: data/campaigns/demo/videos/cam1.mp4 if present, else a generated
1920x1080 clip of 24 tags (tests/synth_tags.py) whose truth is also scored.
``--blur-study`` measures recall against horizontal motion blur for full-frame
scans (quad_decimate 2) and crops (quad_decimate 1, 2, 1 with a 2 retry).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from shakecam.detect import DetectorConfig, detect_frame, detect_video  # noqa: E402
from shakecam.video import probe_video  # noqa: E402

log = logging.getLogger("bench_detect")


def _parse_ids(text: str) -> set[int]:
    ids: set[int] = set()
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            ids.update(range(int(a), int(b) + 1))
        elif part:
            ids.add(int(part))
    return ids


def generate_clip(out_dir: Path, n_frames: int, seed: int = 0) -> tuple[Path, pd.DataFrame]:
    """A 1920x1080 60 fps clip of 24 tags (40-70 px), moving up to 40 px at 3 Hz, 1/165 s exposure."""
    from synth_tags import grid_scene, write_video

    scene = grid_scene(1920, 1080, 24, n_frames, seed=seed, amp_px=40.0, freq_hz=3.0,
                       cell_px_range=(6, 10), exposure_s=1 / 165, ids=range(24))
    scene.n_sub = 8
    path = out_dir / "bench_1080p_24tags.mp4"
    t0 = time.perf_counter()
    truth = write_video(scene, path)
    log.info("generated %s (%d frames) in %.1f s", path, n_frames, time.perf_counter() - t0)
    return path, truth


def render_demo_cam1(out_dir: Path, n_frames: int, seed: int = 0) -> Path:
    """The first ``n_frames`` of the demo campaign's cam1, rendered by shakecam.simulate (1080p, 59.94 fps, 25 tags).

    The same frames as ``simulate_campaign("demo", ..., max_frames=n_frames)`` writes for
    cam1, without the other cameras; the audio track is low noise (detection ignores it).
    """
    from shakecam.simulate import build_world, frame_noise_rng
    from shakecam.simulate.render import CameraRenderer
    from shakecam.simulate.writer import CameraVideoWriter

    path = out_dir / f"demo_cam1_{n_frames}.mp4"
    if path.is_file():
        return path
    t0 = time.perf_counter()
    world = build_world("demo", seed)
    cam = world.cameras[0]
    renderer = CameraRenderer(world.scene, cam, world.motion, world.scenario.render)
    rate = world.scenario.audio_rate_hz
    audio = np.random.default_rng(seed).normal(0.0, 0.002, int(n_frames / float(cam.fps) * rate)).astype(np.float32)
    luma = np.empty((cam.height_px, cam.width_px), np.uint8)
    tmp = path.with_suffix(".part.mp4")
    with CameraVideoWriter(tmp, cam.width_px, cam.height_px, cam.fps, audio, rate, world.scenario.x264_options) as w:
        for k in range(n_frames):
            renderer.sensor(renderer.render_linear(k), frame_noise_rng(seed, 0, k), out=luma)
            w.write(luma)
    tmp.replace(path)
    log.info("rendered %s in %.1f s", path, time.perf_counter() - t0)
    return path


def _score(df: pd.DataFrame, truth: pd.DataFrame) -> str:
    m = truth.merge(df, on=["frame", "tag_id"], how="left", suffixes=("_true", ""))
    found = m["u"].notna()
    du, dv = (m["u"] - m["u_true"])[found], (m["v"] - m["v_true"])[found]
    extra = len(df) - int(found.sum())
    return (f"recall {found.mean():.4f}  bias u/v {du.mean():+.3f}/{dv.mean():+.3f} px  "
            f"std u/v {du.std():.3f}/{dv.std():.3f} px  false/extra {extra}")


def _decode_alone(path: Path, stop: int) -> float:
    """Seconds to decode frames 0..stop-1 to gray (``iter_gray_frames``: what detect_video decodes with)."""
    from shakecam.video import iter_gray_frames

    t0 = time.perf_counter()
    for _ in iter_gray_frames(path, 0, stop):
        pass
    return time.perf_counter() - t0


def _pyav_gray_frames(path: Path, stop: int):
    """Frames 0..stop-1 decoded by PyAV to gray with ``to_ndarray`` (libswscale), as a user writes it."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for k, frame in enumerate(container.decode(stream)):
            if k >= stop:
                break
            yield frame.to_ndarray(format="gray")


def _pyav_gray_alone(path: Path, stop: int) -> float:
    """Seconds to decode frames 0..stop-1 with PyAV to gray (:func:`_pyav_gray_frames`)."""
    t0 = time.perf_counter()
    for _ in _pyav_gray_frames(path, stop):
        pass
    return time.perf_counter() - t0


def _plain_loop(path: Path, family: str, stop: int) -> tuple[float, int]:
    """Seconds for what a user writes in 10 lines: PyAV decode to gray, pupil-apriltags on every full
    frame (quad_decimate 2, its other defaults), one process; and the detections found."""
    from shakecam.detect import get_detector

    # the binding's own defaults (its decode_sharpening 0.25 is written as int 0, see docs/detection.md)
    det = get_detector(family, quad_decimate=2.0, quad_sigma=0.0, refine_edges=True, decode_sharpening=0.0)
    n = 0
    t0 = time.perf_counter()
    for gray in _pyav_gray_frames(path, stop):
        n += len(det.detect(gray))
    return time.perf_counter() - t0, n


def _time_detect_video(path: Path, ids: set[int], stop: int, family: str) -> dict:
    """Wall and CPU seconds of one detect_video default run (the ``--baseline`` subprocess's work)."""
    c0, t0 = time.process_time(), time.perf_counter()
    df = detect_video(path, ids, DetectorConfig(family=family), progress=False, stop_frame=stop)
    return {"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0, "n": len(df)}


def _baseline_round(tree: Path, path: Path, ids: str, stop: int) -> dict:
    """:func:`_time_detect_video` with the shakecam package of checkout ``tree``, in a subprocess."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, __file__, str(path), "--frames", str(stop), "--ids", ids,
                          "--time-detect-video"], env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.splitlines()[-1])


def bench_video(path: Path, ids: set[int], n_frames: int | None, truth: pd.DataFrame | None,
                repeats: int = 2, family: str = "tag25h9", compare: bool = False,
                baseline: Path | None = None, ids_text: str = "") -> None:
    """Decode alone, the plain pupil-apriltags loop and detect_video's default, interleaved, ``repeats`` rounds.

    Every round measures the three one after the other, so that their ratios share the
    machine's load; the ratios are printed per round and for the medians.
    """
    info = probe_video(path)
    stop = info.n_frames if n_frames is None else min(n_frames, info.n_frames)
    print(f"\n{path.name}: {info.width}x{info.height} @ {info.fps:.3f} fps, frames 0-{stop - 1}, "
          f"{len(ids)} expected ids, {repeats} rounds")
    cfg = DetectorConfig(family=family)
    rounds, cpu, base_rounds = [], [], []
    df = None
    for r in range(repeats):
        c0 = time.process_time()
        t_dec = _decode_alone(path, stop)
        c1 = time.process_time()
        t_av = _pyav_gray_alone(path, stop)
        c2 = time.process_time()
        t_plain, n_plain = _plain_loop(path, family, stop)
        c3 = time.process_time()
        t0 = time.perf_counter()
        df = detect_video(path, ids, cfg, progress=False, stop_frame=stop)
        t_det = time.perf_counter() - t0
        c4 = time.process_time()
        rounds.append((t_dec, t_av, t_plain, t_det))
        cpu.append((c1 - c0, c2 - c1, c3 - c2, c4 - c3))
        print(f"  round {r + 1}: decode alone {stop / t_dec:6.1f} f/s (PyAV to_ndarray {stop / t_av:6.1f}), "
              f"plain pupil-apriltags {stop / t_plain:6.1f} f/s, detect_video default {stop / t_det:6.1f} f/s;  "
              f"detect / plain {t_plain / t_det:4.2f}x, detect / decode {t_dec / t_det:4.2f}x "
              f"(/ PyAV to_ndarray {t_av / t_det:4.2f}x)", flush=True)
        if baseline is not None:
            b = _baseline_round(baseline, path, ids_text, stop)
            base_rounds.append((t_dec, t_plain, b["wall"], t_det, c1 - c0, c3 - c2, b["cpu"], c4 - c3))
            print(f"           baseline {baseline}: {stop / b['wall']:6.1f} f/s ({b['n']} detections); "
                  f"baseline / plain {t_plain / b['wall']:4.2f}x, / decode {t_dec / b['wall']:4.2f}x; "
                  f"default / baseline {b['wall'] / t_det:4.2f}x (CPU {b['cpu'] / (c4 - c3):4.2f}x)", flush=True)
    t_dec, t_av, t_plain, t_det = (float(np.median(x)) for x in zip(*rounds))
    st = df.attrs["detect_stats"]
    print(f"  median of {repeats}: decode alone      {stop / t_dec:7.1f} frames/s ({t_dec / stop * 1e3:.1f} ms/frame; "
          f"shakecam.video.iter_gray_frames, detect_video's own decoding)")
    print(f"               PyAV to_ndarray gray {stop / t_av:7.1f} frames/s ({t_av / stop * 1e3:.1f} ms/frame; "
          f"decode + libswscale gray, as a user writes it)")
    print(f"               plain pupil (dec 2)  {stop / t_plain:7.1f} frames/s ({n_plain} detections, any id)")
    print(f"               detect_video default {stop / t_det:7.1f} frames/s ({len(df)} detections, "
          f"{st['full_scans']} full scans, {st['crops']} crops, {st['crop_retries']} retries, "
          f"{st['not_refined']} not refined)")
    print(f"  RATIOS (medians): default detection / plain pupil-apriltags = {t_plain / t_det:.2f}x (goal >= 2.5); "
          f"/ decode alone = {t_dec / t_det:.2f}x, / PyAV to_ndarray decode = {t_av / t_det:.2f}x (goal >= 0.5)")
    per_round = np.array([(p / d, a / d, av / d) for a, av, p, d in rounds])
    print(f"  per-round ratios, median: / plain {np.median(per_round[:, 0]):.2f}x, / decode alone "
          f"{np.median(per_round[:, 1]):.2f}x, / PyAV decode {np.median(per_round[:, 2]):.2f}x")
    c_dec, c_av, c_plain, c_det = (float(np.median(x)) for x in zip(*cpu))
    print(f"  CPU time per frame (all threads, less sensitive to the machine's load): decode alone "
          f"{c_dec / stop * 1e3:.1f} ms, PyAV decode {c_av / stop * 1e3:.1f} ms, plain {c_plain / stop * 1e3:.1f} ms, "
          f"default {c_det / stop * 1e3:.1f} ms; plain / default {c_plain / c_det:.2f}x, "
          f"decode alone / default {c_dec / c_det:.2f}x")
    if base_rounds:
        b = np.array(base_rounds)  # decode, plain, baseline, default wall; decode, plain, baseline, default CPU
        med = np.median
        print(f"  BASELINE {baseline}, per-round ratios, median: baseline / plain {med(b[:, 1] / b[:, 2]):.2f}x, "
              f"/ decode alone {med(b[:, 0] / b[:, 2]):.2f}x; default / plain {med(b[:, 1] / b[:, 3]):.2f}x, "
              f"/ decode alone {med(b[:, 0] / b[:, 3]):.2f}x; default / baseline {med(b[:, 2] / b[:, 3]):.2f}x")
        print(f"  BASELINE CPU per frame, median: decode alone {med(b[:, 4]) / stop * 1e3:.1f} ms, plain "
              f"{med(b[:, 5]) / stop * 1e3:.1f} ms, baseline {med(b[:, 6]) / stop * 1e3:.1f} ms, default "
              f"{med(b[:, 7]) / stop * 1e3:.1f} ms; per-round CPU ratios, median: decode alone / baseline "
              f"{med(b[:, 4] / b[:, 6]):.2f}x, decode alone / default {med(b[:, 4] / b[:, 7]):.2f}x, "
              f"plain / baseline {med(b[:, 5] / b[:, 6]):.2f}x, plain / default {med(b[:, 5] / b[:, 7]):.2f}x")
    if truth is not None:
        print(f"  default detection vs truth: {_score(df, truth[truth.frame < stop])}")
    if compare:  # the other strategies, once, for reference
        for name, c in [("subpixel none", DetectorConfig(family=family, subpixel="none")),
                        ("full-frame strategy", DetectorConfig(family=family, strategy="full"))]:
            t0 = time.perf_counter()
            other = detect_video(path, ids, c, progress=False, stop_frame=stop)
            dt = time.perf_counter() - t0
            pairs = df[["frame", "tag_id"]].merge(other[["frame", "tag_id"]], how="outer", indicator=True)
            vc = pairs["_merge"].value_counts()
            print(f"  {name:20s} {stop / dt:7.1f} frames/s; (frame, tag) pairs: both {vc.get('both', 0)}, "
                  f"only default {vc.get('left_only', 0)}, only {name} {vc.get('right_only', 0)}")


def blur_study(n_place: int = 60, seed: int = 0) -> None:
    """Recall vs horizontal box blur length for the detection modes used by detect_video."""
    from synth_tags import SynthTag, _render_tag, _tag_fine, background

    rng = np.random.default_rng(seed)
    cell = 7  # 49 px tags
    modes = {
        "full dec2": dict(region=False, dec=2.0, retry=None),
        "full dec1": dict(region=False, dec=1.0, retry=None),
        "crop dec1": dict(region=True, dec=1.0, retry=None),
        "crop dec2": dict(region=True, dec=2.0, retry=None),
        "crop dec1+2": dict(region=True, dec=1.0, retry=2.0),
    }
    cfg = DetectorConfig()
    bg_full = background(480, 270, rng)
    print(f"\nblur study: 49 px tag25h9 tags, noise 2, {n_place} placements per L (no codec)")
    print("  L px  " + "  ".join(f"{m:>11s}" for m in modes) + "   margin(crop dec1)")
    for blur_px in [0, 4, 8, 10, 12, 14, 16]:
        hits = {m: 0 for m in modes}
        margins = []
        for i in range(n_place):
            u0, v0 = 240 + rng.uniform(-30, 30), 135 + rng.uniform(-20, 20)
            tid = int(rng.integers(0, 35))
            tag = SynthTag(tid, u0, v0, cell_px=cell)
            n_sub = max(1, 4 * blur_px)
            us = u0 + (np.arange(n_sub) + 0.5) / n_sub * blur_px - blur_px / 2
            frame = bg_full.copy()
            _render_tag(frame, _tag_fine(tid, cell, 2), tag, us, np.full(n_sub, v0), 2)
            frame += rng.normal(0, 2, frame.shape)
            gray = np.clip(np.rint(frame), 0, 255).astype(np.uint8)
            half = 49 * 0.85 + 6 + blur_px / 2
            region = (int(u0 - half - 8), int(v0 - half), int(u0 + half + 8), int(v0 + half))
            for m, spec in modes.items():
                obs = detect_frame(gray, cfg, region=region if spec["region"] else None,
                                   quad_decimate=spec["dec"])
                ok = [o for o in obs if o.tag_id == tid]
                if not ok and spec["retry"] is not None:
                    obs = detect_frame(gray, cfg, region=region, quad_decimate=spec["retry"])
                    ok = [o for o in obs if o.tag_id == tid]
                if ok:
                    hits[m] += 1
                    if m == "crop dec1":
                        margins.append(ok[0].decision_margin)
        med = f"{np.median(margins):6.0f}" if margins else "     -"
        print(f"  {blur_px:4d}  " + "  ".join(f"{hits[m] / n_place:11.0%}" for m in modes) + f"   {med}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("videos", nargs="*", type=Path)
    ap.add_argument("--frames", type=int, default=300, help="frames per video (default 300)")
    ap.add_argument("--ids", default="0-7,10-26", help="expected tag ids for real videos (default: the demo campaign's 25)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--compare", action="store_true",
                    help="also time subpixel none and the full-frame strategy (once each)")
    ap.add_argument("--synthetic", action="store_true",
                    help="a generated clip of 24 tags with exact truth (tests/synth_tags.py) instead of the demo's cam1")
    ap.add_argument("--blur-study", action="store_true")
    ap.add_argument("--baseline", type=Path, default=None, metavar="TREE",
                    help="also time detect_video's default from the shakecam package of this checkout, every round")
    ap.add_argument("--time-detect-video", action="store_true", help=argparse.SUPPRESS)  # --baseline's subprocess
    ap.add_argument("--keep", type=Path, default=None,
                    help="write a rendered or generated clip here and keep it (reused on the next run)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.blur_study:
        blur_study()
        return 0
    if args.time_detect_video:
        print(json.dumps(_time_detect_video(args.videos[0], _parse_ids(args.ids), args.frames, "tag25h9")))
        return 0
    demo_cam1 = REPO / "data/campaigns/demo/videos/cam1.mp4"
    videos = list(args.videos) or ([demo_cam1] if demo_cam1.is_file() and not args.synthetic else [])
    if videos:
        for path in videos:
            bench_video(path, _parse_ids(args.ids), args.frames, None, args.repeats, compare=args.compare,
                        baseline=args.baseline, ids_text=args.ids)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = args.keep or Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        if args.synthetic:
            path, truth = generate_clip(out_dir, args.frames)
            bench_video(path, set(range(24)) | {40, 41}, args.frames, truth, args.repeats, compare=args.compare)
        else:
            print(f"{demo_cam1} not found: rendering the demo's cam1, frames 0-{args.frames - 1} (shakecam.simulate)")
            path = render_demo_cam1(out_dir, args.frames)
            bench_video(path, _parse_ids(args.ids), args.frames, None, args.repeats, compare=args.compare)
    return 0


if __name__ == "__main__":
    sys.exit(main())

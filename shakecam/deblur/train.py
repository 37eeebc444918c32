"""Training, evaluation and the restore hook of the deblurring generator (issue 3).

```python
from shakecam.deblur.train import train, evaluate, load_deblur_fn, load_generator, time_generator
card = train("data/datasets/tags-v1", "models/deblur/ghost-v2.pt", seed=0, max_steps=2800)  # repeatable
fn = load_deblur_fn("models/deblur/ghost-v2.pt")      # fn(crop (h, w) uint8) -> (h, w) uint8
```

``train`` runs on CPU (one thread by default), logs one JSON line per epoch
(``<out>.train.jsonl``: mean losses, validation loss / PSNR / SSIM / detection rate),
keeps the weights with the best validation detection rate, evaluates them on the test
split (:func:`evaluate`) and writes ``<out>.pt`` (state_dict + generator config) and
the model card ``<out>.json`` (dataset name + content hash, params, test metrics,
timing, git commit).

Detection metric: pupil-apriltags through :func:`shakecam.detect.detect_frame` with
the family's detector and the pipeline's filters (hamming <= 1, margin >= 25), on the
crop padded with a 16 px border at its white level, quad_decimate 2 then 1 (as the
restore step does). A crop counts as detected when the true id is found; any other id
(or any detection in a crop without a tag) is a wrong id. Families pupil cannot decode
(tag36h10) are left out of the detection metrics.
"""

from __future__ import annotations

import json
import logging
import math
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from ..detect import DetectorConfig, detect_frame
from .dataset import FAMILIES, FAMILY_NAMES, load_split
from .model import (ContentLoss, DoubleScaleDiscriminator, GeneratorConfig, GhostDeblurGenerator, build_generator,
                    count_params, ragan_ls_d_loss, ragan_ls_g_loss, ssim)

log = logging.getLogger(__name__)

__all__ = ["TrainParams", "train", "train_step", "save_generator", "evaluate", "detect_crop", "load_generator", "load_deblur_fn", "time_generator",
           "BLUR_BINS"]

#: blur-length bins of the metrics, px (streak extent)
BLUR_BINS = (0, 5, 10, 14, 20, 25, 30, 41)
DETECT_PAD_PX = 16


@dataclass
class TrainParams:
    """Training parameters (stored in the model card)."""

    max_steps: int | None = 2800       # the budget: optimisation steps (the learning-rate schedule follows them)
    minutes: float | None = None       # optional wall-clock cap (interactive use; a run it cuts is not repeatable);
                                       # with max_steps None: the legacy time budget (schedule by elapsed time)
    batch: int = 16
    lr: float = 2e-3
    lr_min: float = 2e-5
    lr_d: float = 2e-4
    adv_weight: float = 0.002          # RaGAN-LS weight in the generator loss
    adv_start: float = 0.3             # fraction of training before the discriminator joins
    w_l1: float = 1.0
    w_fft: float = 0.05
    w_edge: float = 0.5
    w_ssim: float = 0.5
    steps_per_epoch: int = 200
    n_val_eval: int = 500
    threads: int = 1
    seed: int = 0
    generator: dict = field(default_factory=lambda: GeneratorConfig().to_dict())


# --------------------------------------------------------------------------- inference


def _prepare_inference(g: torch.nn.Module) -> torch.nn.Module:
    """Eval mode, no grads, channels-last weights (the depthwise convs run 1.5-2x faster on one core), FPN folded.

    A (N, 1, H, W) input is already channels-last contiguous; the convs' outputs follow the weights.
    """
    g.eval()
    for p in g.parameters():
        p.requires_grad_(False)
    g = g.to(memory_format=torch.channels_last)
    if hasattr(g, "fuse"):  # ghost-v2: the linear FPN folded into one conv per level (-25 % time)
        g.fuse()
    return g


def load_generator(path: str | Path) -> tuple[torch.nn.Module, dict]:
    """The generator (eval mode, ready for inference) and the checkpoint's metadata.

    ghost-v2 checkpoints (``config["arch"] == "ghost-v2"``) and the older ghost-v1 ones (no ``arch``).
    """
    ck = torch.load(Path(path), map_location="cpu", weights_only=True)
    g = build_generator(ck["config"])
    g.load_state_dict(ck["state_dict"])
    return _prepare_inference(g), {k: v for k, v in ck.items() if k != "state_dict"}


def save_generator(g: GhostDeblurGenerator, path: str | Path) -> Path:
    """Write ``{"state_dict", "config", "format"}`` to ``path`` atomically (what :func:`load_generator` reads)."""
    path = Path(path)
    sd = {k: v.contiguous() for k, v in g.state_dict().items()}  # plain layout whatever the module's
    ck = {"state_dict": sd, "config": g.config.to_dict(), "format": "shakecam-ghost-deblur/1"}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ck, tmp)
    tmp.replace(path)
    return path


def _to_tensor(crops: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(crops, np.float32)).unsqueeze(1) / 127.5 - 1.0


def _to_uint8(t: torch.Tensor) -> np.ndarray:
    return np.clip(np.rint((t[:, 0].numpy() + 1.0) * 127.5), 0, 255).astype(np.uint8)


def _run_padded(g: GhostDeblurGenerator, crop: np.ndarray) -> np.ndarray:
    h, w = crop.shape
    s = g.stride
    H, W = max(2 * s, -(-h // s) * s), max(2 * s, -(-w // s) * s)  # >= 2x2 at 1/16 (instance norm)
    py, px = H - h, W - w
    img = crop
    if py or px:
        mode = "reflect" if (py < h and px < w) else "edge"
        img = np.pad(crop, ((py // 2, py - py // 2), (px // 2, px - px // 2)), mode=mode)
    with torch.inference_mode():
        out = _to_uint8(g(_to_tensor(img[None])))[0]
    return np.ascontiguousarray(out[py // 2: py // 2 + h, px // 2: px // 2 + w])


def load_deblur_fn(path: str | Path, num_threads: int | None = 1) -> Callable[[np.ndarray], np.ndarray]:
    """``deblur_fn(crop (h, w) uint8) -> (h, w) uint8`` for :func:`shakecam.restore.restore_missing`.

    Any crop size: reflect-padded (centred; edge-padded when the pad exceeds the crop)
    to a multiple of the network stride (16), at least 32, run, cropped back. ``num_threads`` (default 1, None: leave as is) is passed to
    ``torch.set_num_threads`` once, here.
    """
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    g, _ = load_generator(path)

    def deblur_fn(crop: np.ndarray) -> np.ndarray:
        crop = np.asarray(crop)
        if crop.ndim != 2 or crop.dtype != np.uint8:
            raise ValueError(f"deblur_fn needs a (h, w) uint8 crop, got {crop.shape} {crop.dtype}")
        return _run_padded(g, crop)

    deblur_fn.generator = g  # type: ignore[attr-defined]
    return deblur_fn


def time_generator(g: GhostDeblurGenerator, size: int = 128, n: int = 50) -> dict:
    """ms per (size x size) crop, one call at a time, at the current torch thread count."""
    x = torch.zeros(1, 1, size, size).uniform_(-1, 1, generator=torch.Generator().manual_seed(0))
    ts = []
    with torch.inference_mode():
        for _ in range(5):
            g(x)
        for _ in range(n):
            t = time.perf_counter()
            g(x)
            ts.append(time.perf_counter() - t)
    ts = np.array(ts) * 1e3
    return {"size_px": size, "threads": torch.get_num_threads(), "median_ms": round(float(np.median(ts)), 3),
            "min_ms": round(float(ts.min()), 3), "p90_ms": round(float(np.percentile(ts, 90)), 3)}


# --------------------------------------------------------------------------- detection metric


def detect_crop(crop: np.ndarray, family: str) -> list:
    """pupil-apriltags on a crop padded with a border at its white level: list of (tag_id, corners (4, 2)).

    Corners are in the crop's coordinates (OpenCV convention, aruco order).
    Decimate 2, then 1 if nothing was found.
    """
    white = int(np.percentile(crop, 99))
    p = DETECT_PAD_PX
    img = np.pad(crop, p, mode="constant", constant_values=white)
    cfg = DetectorConfig(family=family)
    for dec in (2.0, 1.0):
        obs = detect_frame(img, cfg, quad_decimate=dec)
        if obs:
            return [(int(o.tag_id), np.asarray(o.corners) - p) for o in obs]
    return []


def _detect_batch(crops: np.ndarray, data: dict, idx: np.ndarray) -> dict:
    """Per sample: detected (true id), wrong (any other id), centre error px (NaN if not detected)."""
    n = len(idx)
    det = np.zeros(n, bool)
    wrong = np.zeros(n, bool)
    err = np.full(n, np.nan)
    for j, i in enumerate(idx):
        f = int(data["family"][i])
        if f < 0:  # no tag: any detection of any decodable family is wrong
            for fam in sorted({v[1] for v in FAMILIES.values() if v[1]}):
                if detect_crop(crops[j], fam):
                    wrong[j] = True
            continue
        fam = FAMILIES[FAMILY_NAMES[f]][1]
        obs = detect_crop(crops[j], fam)
        tid = int(data["tag_id"][i])
        for oid, corners in obs:
            if oid == tid:
                det[j] = True
                err[j] = float(np.linalg.norm(corners.mean(axis=0) - data["corners"][i].mean(axis=0)))
            else:
                wrong[j] = True
    return {"detected": det, "wrong": wrong, "centre_err_px": err}


def _deblur_all(g: GhostDeblurGenerator, blurry: np.ndarray, batch: int = 64) -> np.ndarray:
    out = np.empty_like(blurry)
    with torch.inference_mode():
        for k in range(0, len(blurry), batch):
            out[k:k + batch] = _to_uint8(g(_to_tensor(blurry[k:k + batch])))
    return out


def _psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2, axis=(1, 2))
    return 10 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-3))


def _ssim_np(a: np.ndarray, b: np.ndarray) -> float:
    with torch.inference_mode():
        return float(ssim(_to_tensor(a).add(1).div(2), _to_tensor(b).add(1).div(2)))


def evaluate(g: torch.nn.Module, data: dict, idx: np.ndarray | None = None, detection: bool = True,
             raw_cache: dict | None = None) -> dict:
    """Metrics of the generator on a split: PSNR / SSIM raw vs deblurred and detection by blur bin.

    ``raw_cache``: a dict kept across calls on the same split and indices (the raw crops'
    detections are computed once).
    """
    idx = np.arange(len(data["blurry"])) if idx is None else np.asarray(idx)
    blurry, sharp = data["blurry"][idx], data["sharp"][idx]
    deb = _deblur_all(g, blurry)
    res = {"n": int(len(idx)),
           "psnr_raw_db": round(float(np.mean(_psnr(blurry, sharp))), 3),
           "psnr_deblurred_db": round(float(np.mean(_psnr(deb, sharp))), 3),
           "ssim_raw": round(_ssim_np(blurry, sharp), 4),
           "ssim_deblurred": round(_ssim_np(deb, sharp), 4)}
    if not detection:
        return res
    fam = data["family"][idx]
    decodable = np.array([f >= 0 and FAMILIES[FAMILY_NAMES[f]][1] is not None for f in fam])
    notag = fam < 0
    keep = decodable | notag
    sel = idx[keep]
    if raw_cache is not None and "raw" in raw_cache:
        raw = raw_cache["raw"]
    else:
        raw = _detect_batch(blurry[keep], data, sel)
        if raw_cache is not None:
            raw_cache["raw"] = raw
    dbl = _detect_batch(deb[keep], data, sel)
    tags = decodable[keep]
    L = data["blur_px"][sel]
    bins = []
    for lo, hi in zip(BLUR_BINS[:-1], BLUR_BINS[1:]):
        m = tags & (L >= lo) & (L < hi)
        k = int(m.sum())
        r, d = raw["detected"][m], dbl["detected"][m]
        bins.append({"blur_px": f"{lo}-{hi}", "n": k,
                     "raw": round(float(r.mean()), 4) if k else None,
                     "deblurred": round(float(d.mean()), 4) if k else None,
                     "either": round(float((r | d).mean()), 4) if k else None,
                     "restored_share_of_raw_misses": round(float(d[~r].mean()), 4) if (~r).sum() else None})
    n_tags = int(tags.sum())
    res.update({
        "n_detection_tags": n_tags, "n_no_tag": int(notag.sum()),
        "detect_raw": round(float(raw["detected"][tags].mean()), 4),
        "detect_deblurred": round(float(dbl["detected"][tags].mean()), 4),
        "detect_either": round(float((raw["detected"] | dbl["detected"])[tags].mean()), 4),
        "wrong_id_raw": int(raw["wrong"].sum()), "wrong_id_deblurred": int(dbl["wrong"].sum()),
        "wrong_id_rate_deblurred": round(float(dbl["wrong"].mean()), 5),
        "false_on_no_tag_deblurred": int(dbl["wrong"][~tags].sum()),
        "centre_err_px_median_raw": _nanround(np.nanmedian(raw["centre_err_px"]) if raw["detected"].any() else np.nan),
        "centre_err_px_median_deblurred": _nanround(np.nanmedian(dbl["centre_err_px"]) if dbl["detected"].any() else np.nan),
        "centre_err_px_p95_deblurred": _nanround(np.nanpercentile(dbl["centre_err_px"], 95) if dbl["detected"].any() else np.nan),
        "by_blur": bins,
    })
    return res


def _nanround(x) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 3)


# --------------------------------------------------------------------------- training


def _git_commit() -> str | None:
    try:
        c = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10).stdout.strip()
        return c + ("-dirty" if dirty else "")
    except Exception:  # noqa: BLE001 - no git: no commit in the card
        return None


def _batch(data_b: torch.Tensor, data_s: torch.Tensor, rng: np.random.Generator, b: int):
    i = rng.integers(0, len(data_b), size=b)
    x, y = data_b[i].float() / 127.5 - 1, data_s[i].float() / 127.5 - 1
    x, y = x.unsqueeze(1), y.unsqueeze(1)
    if rng.random() < 0.5:
        x, y = x.flip(-1), y.flip(-1)
    if rng.random() < 0.5:
        x, y = x.flip(-2), y.flip(-2)
    return x, y


def train_step(g, d, opt_g, opt_d, content: ContentLoss, x, y, adv_weight: float) -> dict:
    """One optimisation step of the generator (and of the discriminator when adv_weight > 0)."""
    out = g(x)
    loss_c, terms = content(out, y)
    logs = {"content": loss_c.item(), **terms}
    loss = loss_c
    if adv_weight > 0 and d is not None:
        opt_d.zero_grad(set_to_none=True)
        ld = ragan_ls_d_loss(d(y), d(out.detach()))
        ld.backward()
        opt_d.step()
        real = [r.detach() for r in d(y)]
        lg = ragan_ls_g_loss(real, d(out))
        loss = loss + adv_weight * lg
        logs.update(d_loss=ld.item(), g_adv=lg.item())
    opt_g.zero_grad(set_to_none=True)
    loss.backward()
    opt_g.step()
    logs["total"] = loss.item()
    return logs


def _set_determinism(threads: int, seed: int) -> dict:
    """Fixed thread count, seeds and deterministic kernels; returns the previous settings."""
    prev = {"threads": torch.get_num_threads(), "deterministic": torch.are_deterministic_algorithms_enabled(),
            "mkldnn_deterministic": torch.backends.mkldnn.deterministic}
    torch.set_num_threads(int(threads))
    torch.use_deterministic_algorithms(True)
    torch.backends.mkldnn.deterministic = True
    torch.manual_seed(seed)
    return prev


def _restore_determinism(prev: dict) -> None:
    torch.set_num_threads(prev["threads"])
    torch.use_deterministic_algorithms(prev["deterministic"])
    torch.backends.mkldnn.deterministic = prev["mkldnn_deterministic"]


def train(dataset_dir: str | Path, out_path: str | Path = "models/deblur/ghost-v2.pt", minutes: float | None = None,
          seed: int = 0, **params) -> dict:
    """Train the generator on a dataset made by :func:`shakecam.deblur.dataset.make_dataset`.

    Repeatable: the budget is ``max_steps`` optimisation steps (default 2800, as params.yaml), the
    learning rate and the discriminator's start follow the step count, the batches come
    from ``default_rng(seed)``, the weights from ``torch.manual_seed(seed)``, torch runs
    ``threads`` (1) threads with deterministic algorithms; the same dataset, parameters
    and seed give the same weights and test metrics (on the same machine / torch build).

    Parameters
    ----------
    dataset_dir : str or Path
        ``data/datasets/NAME`` (shards + manifest.json).
    out_path : str or Path
        ``models/deblur/NAME.pt``; the card goes to ``NAME.json``, the log to
        ``NAME.train.jsonl``.
    minutes : float, optional
        Wall-clock cap of the optimisation (evaluation included); None or <= 0: none.
        A run the cap stops is marked ``"stopped_by": "minutes"`` in the card (not
        repeatable). With ``max_steps=None`` it is the legacy time budget (the schedule
        follows elapsed time; not repeatable either).
    seed : int
    **params
        Overrides of :class:`TrainParams` fields.

    Returns
    -------
    dict
        The model card.
    """
    minutes = float(minutes) if minutes is not None and float(minutes) > 0 else None
    tp = TrainParams(minutes=minutes, seed=int(seed), **params)
    if tp.max_steps is None and tp.minutes is None:
        raise ValueError("train needs max_steps or minutes")
    if tp.max_steps is None:
        log.warning("time budget (%.1f min) without max_steps: the run is not repeatable", tp.minutes)
    prev = _set_determinism(tp.threads, tp.seed)
    try:
        return _train(Path(dataset_dir), Path(out_path), tp)
    finally:
        _restore_determinism(prev)


def _train(dataset_dir: Path, out_path: Path, tp: TrainParams) -> dict:
    commit = _git_commit()  # the code the run starts with (commits made during a run must not be recorded)
    rng = np.random.default_rng(tp.seed)
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    out_path.parent.mkdir(parents=True, exist_ok=True)
    log_path = out_path.with_suffix(".train.jsonl")
    tr = load_split(dataset_dir, "train")
    va = load_split(dataset_dir, "val")
    te = load_split(dataset_dir, "test")
    tb, ts = torch.from_numpy(tr["blurry"]), torch.from_numpy(tr["sharp"])
    val_idx = np.arange(min(tp.n_val_eval, len(va["blurry"])))

    gen = dict(tp.generator)
    if gen.get("arch", "ghost-v2") == "ghost-v2":  # overrides of the ghost-v2 defaults
        gen = {**GeneratorConfig().to_dict(), **gen}
    g = build_generator(gen)
    gcfg = g.config
    tp.generator = gcfg.to_dict()
    d = DoubleScaleDiscriminator()
    # channels-last: the depthwise convs are 1.3x faster per training step on one core
    g = g.to(memory_format=torch.channels_last)
    d = d.to(memory_format=torch.channels_last)
    content = ContentLoss(tp.w_l1, tp.w_fft, tp.w_edge, tp.w_ssim)
    opt_g = torch.optim.Adam(g.parameters(), lr=tp.lr, betas=(0.9, 0.999))
    opt_d = torch.optim.Adam(d.parameters(), lr=tp.lr_d, betas=(0.5, 0.999))
    raw_val: dict = {}

    best = {"score": -1.0, "state": None, "epoch": -1}
    t0 = time.perf_counter()
    budget = tp.minutes * 60.0 if tp.minutes else None
    step, epoch = 0, 0
    stopped_by = "max_steps" if tp.max_steps else "minutes"
    log_path.write_text("")
    done = False
    while not done:
        g.train()
        acc: dict[str, list] = {}
        te0 = time.perf_counter()
        for _ in range(tp.steps_per_epoch):
            elapsed = time.perf_counter() - t0
            if budget is not None and elapsed >= budget:
                stopped_by = "minutes"
                done = True
                break
            prog = step / tp.max_steps if tp.max_steps else elapsed / budget
            if prog >= 1.0:
                done = True
                break
            lr = tp.lr_min + 0.5 * (tp.lr - tp.lr_min) * (1 + math.cos(math.pi * min(prog, 1.0)))
            for pg in opt_g.param_groups:
                pg["lr"] = lr
            x, y = _batch(tb, ts, rng, tp.batch)
            adv = tp.adv_weight if prog >= tp.adv_start else 0.0
            logs = train_step(g, d, opt_g, opt_d, content, x, y, adv)
            for k, v in logs.items():
                acc.setdefault(k, []).append(v)
            step += 1
        if not acc:
            break
        g.eval()
        val = evaluate(g, va, val_idx, detection=True, raw_cache=raw_val)
        rec = {"epoch": epoch, "step": step, "elapsed_s": round(time.perf_counter() - t0, 1),
               "epoch_s": round(time.perf_counter() - te0, 1), "lr": lr,
               "train": {k: round(float(np.mean(v)), 5) for k, v in acc.items()},
               "val": {k: v for k, v in val.items() if k != "by_blur"}}
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        log.info("epoch %d step %d: loss %.4f val psnr %.2f det %.3f (raw %.3f) wrong %d", epoch, step,
                 rec["train"]["total"], val["psnr_deblurred_db"], val["detect_deblurred"], val["detect_raw"],
                 val["wrong_id_deblurred"])
        score = val["detect_deblurred"] - 0.01 * val["wrong_id_deblurred"]
        if score >= best["score"]:
            best = {"score": score, "state": {k: v.clone() for k, v in g.state_dict().items()}, "epoch": epoch}
        epoch += 1
    train_s = time.perf_counter() - t0
    g.load_state_dict(best["state"])
    g.eval()
    test = evaluate(g, te)
    save_generator(g, out_path)
    timing = time_generator(load_generator(out_path)[0], 128)
    card = {
        "name": out_path.stem,
        "model_file": out_path.name,
        "format": "shakecam-ghost-deblur/1",
        "architecture": f"Ghost-DeblurGAN-style FPN generator {gcfg.arch if hasattr(gcfg, 'arch') else 'ghost-v1'} "
                        f"(shakecam.deblur.model.{type(g).__name__})",
        "generator_config": gcfg.to_dict(),
        "n_params": count_params(g),
        "file_bytes": out_path.stat().st_size,
        "dataset": {"name": manifest["name"], "content_hash": manifest["content_hash"], "counts": manifest["counts"],
                    "seed": manifest["seed"]},
        "train_params": asdict(tp),
        "training": {"steps": step, "epochs": epoch, "best_epoch": best["epoch"], "stopped_by": stopped_by,
                     "repeatable": stopped_by == "max_steps", "train_s": round(train_s, 1),
                     "torch": torch.__version__, "threads": torch.get_num_threads(),
                     "deterministic_algorithms": torch.are_deterministic_algorithms_enabled()},
        "weights_sha256": _state_sha256(g),
        "test_metrics": test,
        "timing_128": timing,
        "git_commit": commit,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "input": "(h, w) uint8 luma crop; scaled to [-1, 1]; output clamp(tanh(f) + x, -1, 1) back to uint8",
    }
    tmp = out_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(card, indent=1))
    tmp.replace(out_path.with_suffix(".json"))
    return card


def _state_sha256(g: torch.nn.Module) -> str:
    """sha256 of the weights (names, shapes and float32 bytes in a plain layout): equal for identical runs."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(g.state_dict().items()):
        h.update(k.encode())
        h.update(str(tuple(v.shape)).encode())
        h.update(v.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def main(argv=None) -> None:
    """``python -m shakecam.deblur.train DATASET_DIR OUT.pt --max-steps 2800 --seed 0 [--minutes CAP]``"""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("dataset_dir")
    ap.add_argument("out_path")
    ap.add_argument("--max-steps", type=int, default=TrainParams.max_steps)
    ap.add_argument("--minutes", type=float, default=None, help="wall-clock cap (0 or none: no cap)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    card = train(a.dataset_dir, a.out_path, a.minutes, a.seed, max_steps=a.max_steps)
    print(json.dumps(card["test_metrics"], indent=1))


if __name__ == "__main__":
    main()

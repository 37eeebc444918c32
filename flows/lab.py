"""Lab-wide processing: many campaigns, cameras in parallel, resume after faults (docs/lab.md).

``process_lab`` maps the per-camera detection over campaigns x cameras (at most
``max_concurrent_cameras`` detection tasks in flight), then runs each campaign's merge
steps (``flows.campaign.MERGE_STEPS``, then metrics and report) as soon as its own
detections are done, alongside the other campaigns. The tasks are those of
``tasks/steps.py``; this module only schedules them and decides what can be skipped.

- **Failure isolation.** A campaign whose validation or any step fails is marked
  ``failed`` with the error message (which names the file) in
  ``<results_root>/lab_summary.json``; the other campaigns go on.
- **Resume.** Every finished detection writes ``stages/detect/<camera>.done.json`` and
  every finished merge step ``stages/<step>.done.json``: the step's key (a hash of its
  inputs' fingerprints, its parameters section, its code and the keys of the steps
  before it) and the SHA-256 of the files it wrote. A rerun skips a step whose manifest
  key matches and whose outputs are unchanged, so a run killed mid-way (or a lost
  worker) redoes only what had not finished; the pipeline being deterministic, the
  results are byte-identical to an unbroken run.
- **Runners.** Local threads by default; ``task_runner=task_runner_for(address)`` runs
  the same flow on a Dask cluster (the results root must then be on a filesystem that
  the flow process and every worker share; export PREFECT_API_URL to the workers).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from prefect import flow, get_run_logger
from prefect.futures import wait

from flows.campaign import MERGE_STEPS
from shakecam.errors import CampaignError
from shakecam.io import read_json, sha256_file, write_json
from shakecam.layout import ResultsLayout
from shakecam.steps import STEPS
from tasks import steps

REPO = Path(__file__).resolve().parents[1]
SUMMARY_NAME = "lab_summary.json"
MANIFEST_VERSION = 1
FINGERPRINT_HEAD_BYTES = 1 << 20

# ------------------------------------------------------------------------------------ the steps
#: the steps after detection, in order: the registry's merge steps, then metrics and report
LAB_STEPS: tuple[str, ...] = (*MERGE_STEPS, "metrics", "report")


def _submit_step(step: str, campaign_dir: str, results_dir: str, params: dict, evaluate: bool):
    if step in MERGE_STEPS:
        return MERGE_STEPS[step].submit(campaign_dir, results_dir, params)
    if step == "metrics":
        return steps.metrics.submit(campaign_dir, results_dir, params, evaluate)
    if step == "report":
        return steps.report.submit(results_dir, campaign_dir)
    raise KeyError(step)


# ------------------------------------------------------------------------- fingerprints, manifests
def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def hash_json(obj) -> str:
    """SHA-256 of ``obj`` as canonical JSON (sorted keys)."""
    return _sha256_bytes(json.dumps(obj, sort_keys=True, default=str).encode())


def file_fingerprint(path: str | Path) -> dict:
    """A cheap fingerprint of an input file: size, mtime (ns) and the SHA-256 of its first MiB.

    Cheap on multi-GB videos; a copy without preserved times (``cp`` without ``-p``)
    changes it, which only costs a rerun.
    """
    path = Path(path)
    st = path.stat()
    with open(path, "rb") as f:
        head = f.read(FINGERPRINT_HEAD_BYTES)
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256_first_mib": _sha256_bytes(head)}


def campaign_fingerprint(campaign_dir: str | Path) -> dict:
    """Fingerprint of every file of a campaign folder (campaign.yaml, videos, reference, truth)."""
    root = Path(campaign_dir)
    return {str(p.relative_to(root)): file_fingerprint(p) for p in sorted(root.rglob("*"))
            if p.is_file() and not p.name.startswith(".")}


_CODE_HASHES: dict[str, str] = {}


def code_hash(step: str) -> str:
    """SHA-256 over the source the step runs (the registry's code files: its module, the
    shakecam modules it imports, transitively, and the parameters' defaults), plus
    tasks/steps.py (the task that calls it)."""
    if step in _CODE_HASHES:
        return _CODE_HASHES[step]
    files = {*STEPS[step].code_files(), REPO / "tasks" / "steps.py"}
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(str(f.relative_to(REPO)).encode() + b"\0" + f.read_bytes() + b"\0")
    _CODE_HASHES[step] = h.hexdigest()
    return _CODE_HASHES[step]


def params_for(step: str, params: dict) -> dict:
    return {s: params.get(s) for s in STEPS[step].params}


def detect_key(campaign_dir: str | Path, camera: str, video: str | Path, params: dict) -> str:
    """Key of one camera's detection: its video, campaign.yaml, the detect parameters, the code."""
    return hash_json({"v": MANIFEST_VERSION, "step": "detect", "camera": camera,
                      "video": file_fingerprint(video),
                      "campaign_yaml": file_fingerprint(Path(campaign_dir) / "campaign.yaml"),
                      "params": params_for("detect", params), "code": code_hash("detect")})


def git_commit() -> str | None:
    """The code version metrics.json records (shakecam.steps.metrics.code_commit), once per process."""
    if "commit" not in _CODE_HASHES:
        from shakecam.steps.metrics import code_commit

        _CODE_HASHES["commit"] = code_commit() or ""
    return _CODE_HASHES["commit"] or None


def step_key(step: str, campaign_fp: dict, upstream: list[str], params: dict, evaluate: bool = False) -> str:
    """Key of a merge step: the campaign's files, the keys of every step before it, its
    parameters and its code. metrics.json records the code's last commit (provenance), so a
    commit that changes the code redoes metrics (and report, which follows it): cheap, and keeps provenance true."""
    return hash_json({"v": MANIFEST_VERSION, "step": step, "inputs": campaign_fp, "upstream": upstream,
                      "params": params_for(step, params), "code": code_hash(step),
                      "evaluate": bool(evaluate) if step == "metrics" else None,
                      "git_commit": git_commit() if step == "metrics" else None})


def detect_manifest_path(results_dir, camera: str) -> Path:
    return ResultsLayout(results_dir).detect_dir / f"{camera}.done.json"


def step_manifest_path(results_dir, step: str) -> Path:
    return ResultsLayout(results_dir).stages_dir / f"{step}.done.json"


def detect_outputs(camera: str) -> tuple[str, ...]:
    """One camera's share of the detect step's outputs."""
    layout = ResultsLayout(".")
    return tuple(layout.relative(p) for p in (layout.raw_detections(camera), layout.video_info(camera),
                                              layout.frame_times(camera)))


def step_outputs(step: str) -> tuple[str, ...]:
    return STEPS[step].outputs


def _output_files(results_dir: Path, outputs) -> dict[str, str]:
    """relative path -> SHA-256 for the outputs (folders: every file but timings and temp files)."""
    out: dict[str, str] = {}
    for rel in outputs:
        p = results_dir / rel
        files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else []
        for f in files:
            if f.name.startswith(".") or f.name.endswith(".done.json"):
                continue
            out[str(f.relative_to(results_dir))] = sha256_file(f)
    return out


def write_manifest(path: Path, results_dir, key: str, outputs, extra: dict | None = None) -> Path:
    files = _output_files(Path(results_dir), outputs)
    return write_json({"version": MANIFEST_VERSION, "key": key, "outputs": files, **(extra or {})}, path)


def manifest_matches(path: Path, results_dir, key: str, outputs) -> bool:
    """True when the manifest exists, has this key, and every output it recorded is unchanged."""
    try:
        m = read_json(path)
    except (OSError, ValueError):
        return False
    if m.get("version") != MANIFEST_VERSION or m.get("key") != key or not m.get("outputs"):
        return False
    return _output_files(Path(results_dir), outputs) == m["outputs"]


# ------------------------------------------------------------------------------------ registry
def discover_campaigns(registry: str | Path) -> list[Path]:
    """Campaign folders of a registry:

    - a folder: every subfolder holding a campaign.yaml (e.g. ``data/campaigns``);
    - a YAML file with ``campaigns:`` (paths relative to the file; entries a path or {path: ...});
    - a params.yaml with ``lab: {campaigns: [name, ...]}`` (what dvc.yaml's foreach stages use):
      folders ``<lab.campaigns_root, default data/campaigns>/<name>``, relative to the file.
    """
    import yaml

    reg = Path(registry)
    if reg.is_dir():
        return sorted(p.parent for p in reg.glob("*/campaign.yaml"))
    if reg.is_file():
        try:
            doc = yaml.safe_load(reg.read_text()) or {}
        except yaml.YAMLError:
            raise CampaignError(reg, None, "not valid YAML") from None
        doc = doc if isinstance(doc, dict) else {}
        field_name, base = "campaigns", reg.parent
        if "campaigns" not in doc and isinstance(doc.get("lab"), dict):
            field_name, base = "lab.campaigns", reg.parent / doc["lab"].get("campaigns_root", "data/campaigns")
            entries = doc["lab"].get("campaigns")
        else:
            entries = doc.get("campaigns")
        if not isinstance(entries, list):
            raise CampaignError(reg, field_name, "expected a list of campaign folders")
        out = []
        for i, e in enumerate(entries):
            p = e.get("path") if isinstance(e, dict) else e
            if not isinstance(p, str):
                raise CampaignError(reg, f"{field_name}[{i}]", "expected a path or {path: ...}")
            out.append((base / p) if not Path(p).is_absolute() else Path(p))
        return out
    raise CampaignError(reg, None, "campaign registry not found (a folder of campaigns or a YAML list)")


def campaign_names(campaign_dirs) -> dict[str, str]:
    """Result-folder name (the campaign folder's name) -> campaign folder; duplicates raise."""
    names: dict[str, str] = {}
    for d in campaign_dirs:
        d = Path(d)
        name = d.resolve().name
        if name in names:
            raise CampaignError(d, None, f"two campaigns named {name!r} ({names[name]}): results would collide")
        names[name] = str(d)
    return names


# ------------------------------------------------------------------------------------ the flow
@dataclass
class _Campaign:
    name: str
    campaign_dir: str
    results_dir: str
    status: str = "pending"  # pending | running | ok | failed
    cameras: dict[str, str] = field(default_factory=dict)  # camera -> queued | running | ran | skipped | failed
    steps: dict[str, str] = field(default_factory=dict)  # step -> ran | skipped | running | failed
    detect_keys: dict[str, str] = field(default_factory=dict)
    step_keys: list[str] = field(default_factory=list)
    fingerprint: dict | None = None
    next_step: int = 0
    error: str | None = None
    error_type: str | None = None
    failed_step: str | None = None

    def summary(self) -> dict:
        metrics = ResultsLayout(self.results_dir).metrics
        return {"campaign_dir": self.campaign_dir, "results_dir": self.results_dir, "status": self.status,
                "error": self.error, "error_type": self.error_type, "failed_step": self.failed_step,
                "metrics": str(metrics) if self.status == "ok" else None,
                "cameras": dict(self.cameras), "steps": dict(self.steps)}


def _error_text(exc: BaseException) -> tuple[str, str]:
    # a CampaignError's message names the file and the field; anything else: type + message
    text = str(exc) or repr(exc)
    return type(exc).__name__, text.splitlines()[0] if text else type(exc).__name__


def _outcome(future):
    """(ok, value or exception) of a finished Prefect future (threads or Dask)."""
    try:
        value = future.result(raise_on_failure=False)
    except BaseException as exc:  # noqa: BLE001 - e.g. a Dask KilledWorker: the campaign fails, not the lab
        return False, exc
    if isinstance(value, BaseException):
        return False, value
    return True, value


@flow(name="process-lab")
def process_lab(campaign_dirs: list[str], results_root: str, params: dict, max_concurrent_cameras: int = 2,
                evaluate: bool = False, progress: bool = False, resume: bool = True) -> dict:
    """Every campaign: detection per camera (at most ``max_concurrent_cameras`` at once over the
    whole lab), then its merge steps, metrics and report. Returns the lab summary (also written
    to ``<results_root>/lab_summary.json``): per campaign its status, error and metrics path.

    With ``resume`` (default) a step whose manifest matches is skipped (module docstring).
    """
    log = get_run_logger()
    t0 = time.perf_counter()
    root = Path(results_root)
    root.mkdir(parents=True, exist_ok=True)
    max_concurrent_cameras = max(1, int(max_concurrent_cameras))
    camps = {name: _Campaign(name, d, str(root / name)) for name, d in campaign_names(campaign_dirs).items()}
    inflight: dict = {}  # future -> (kind, campaign name, camera or step)
    detect_queue: deque[tuple[str, str]] = deque()

    def write_summary(final: bool = False) -> dict:
        n_ok = sum(c.status == "ok" for c in camps.values())
        n_failed = sum(c.status == "failed" for c in camps.values())
        doc = {"results_root": str(root), "status": ("ok" if n_ok == len(camps) else "failed" if n_ok == 0
                                                     else "partial") if final else "running",
               "n_campaigns": len(camps), "n_ok": n_ok, "n_failed": n_failed,
               "campaigns": {n: c.summary() for n, c in camps.items()}}
        if final:
            doc["wall_s"] = round(time.perf_counter() - t0, 3)
        write_json(doc, root / SUMMARY_NAME)
        return doc

    def fail(c: _Campaign, step: str, exc: BaseException) -> None:
        if c.status == "failed":
            return
        c.status, c.failed_step = "failed", step
        c.error_type, c.error = _error_text(exc)
        log.error("campaign %s failed at %s: %s", c.name, step, c.error)
        for job in [j for j in detect_queue if j[0] == c.name]:
            detect_queue.remove(job)
            c.cameras[job[1]] = "not run"
        write_summary()

    def start_detection(c: _Campaign, cameras: list[str]) -> None:
        from shakecam.campaign import load_campaign

        campaign = load_campaign(c.campaign_dir)
        c.fingerprint = campaign_fingerprint(c.campaign_dir)
        c.status = "running"
        for cam in cameras:
            key = detect_key(c.campaign_dir, cam, campaign.cameras[cam].video, params)
            c.detect_keys[cam] = key
            manifest = detect_manifest_path(c.results_dir, cam)
            if resume and manifest_matches(manifest, c.results_dir, key, detect_outputs(cam)):
                c.cameras[cam] = "skipped"
                log.info("campaign %s: camera %s already detected (manifest matches): skipped", c.name, cam)
            else:
                manifest.unlink(missing_ok=True)
                c.cameras[cam] = "queued"
                detect_queue.append((c.name, cam))
        maybe_merge(c)

    def maybe_merge(c: _Campaign) -> None:
        if c.status == "running" and all(s in ("ran", "skipped") for s in c.cameras.values()):
            advance(c)

    def advance(c: _Campaign) -> None:
        """Skip finished merge steps; submit the next one that is not (or finish the campaign)."""
        while c.next_step < len(LAB_STEPS):
            step = LAB_STEPS[c.next_step]
            upstream = [c.detect_keys[k] for k in sorted(c.detect_keys)] + c.step_keys
            key = step_key(step, c.fingerprint, upstream, params, evaluate)
            manifest = step_manifest_path(c.results_dir, step)
            if resume and manifest_matches(manifest, c.results_dir, key, step_outputs(step)):
                c.steps[step] = "skipped"
                c.step_keys.append(key)
                c.next_step += 1
                continue
            manifest.unlink(missing_ok=True)
            c.steps[step] = "running"
            fut = _submit_step(step, c.campaign_dir, c.results_dir, params, evaluate)
            inflight[fut] = ("step", c.name, step, key)
            return
        c.status = "ok"
        log.info("campaign %s: done", c.name)
        write_summary()

    def on_done(fut) -> None:
        kind, name, what, key = inflight.pop(fut)
        c = camps[name]
        ok, value = _outcome(fut)
        if kind == "validate":
            if not ok:
                return fail(c, "validate", value)
            try:
                start_detection(c, list(value))
            except Exception as exc:  # noqa: BLE001 - e.g. a file vanished between validate and here
                fail(c, "validate", exc)
        elif kind == "detect":
            if not ok:
                c.cameras[what] = "failed"
                return fail(c, f"detect {what}", value)
            write_manifest(detect_manifest_path(c.results_dir, what), c.results_dir, key, detect_outputs(what),
                           {"camera": what, "step": "detect"})
            c.cameras[what] = "ran"
            maybe_merge(c)
        else:
            if not ok:
                c.steps[what] = "failed"
                return fail(c, what, value)
            write_manifest(step_manifest_path(c.results_dir, what), c.results_dir, key, step_outputs(what),
                           {"step": what})
            c.steps[what] = "ran"
            c.step_keys.append(key)
            c.next_step += 1
            if c.status == "running":
                advance(c)

    write_summary()
    for c in camps.values():
        inflight[steps.validate.submit(c.campaign_dir)] = ("validate", c.name, None, None)
    while inflight or detect_queue:
        n_detect = sum(1 for v in inflight.values() if v[0] == "detect")
        while detect_queue and n_detect < max_concurrent_cameras:
            name, cam = detect_queue.popleft()
            c = camps[name]
            c.cameras[cam] = "running"
            fut = steps.detect_camera.submit(c.campaign_dir, c.results_dir, cam, params, progress)
            inflight[fut] = ("detect", name, cam, c.detect_keys[cam])
            n_detect += 1
        done, _ = wait(list(inflight), timeout=1.0)
        for fut in done:
            on_done(fut)
    return write_summary(final=True)


# ------------------------------------------------------------ deployment entrypoint (prefect.yaml)
@flow(name="run-lab")
def run_lab(campaigns: list[str] | None = None, registry: str = "data/campaigns",
            results_root: str = "data/results/lab", params_file: str | None = "params.yaml",
            max_concurrent_cameras: int = 2, evaluate: bool = False, resume: bool = True,
            dask_address: str | None = None) -> dict:
    """`shakecam run-all` as a Prefect deployment (prefect.yaml, docs/lab.md): the campaign folders
    ``campaigns``, or when none are given every campaign of ``registry`` (the forms of
    ``discover_campaigns``); a params.yaml by name (None: the defaults). Paths are relative to
    the repository (the deployment's working directory). Runs ``process_lab`` as a subflow;
    the run fails (after lab_summary.json is written) when a campaign failed, as run-all exits 1."""
    from flows.campaign import task_runner_for
    from shakecam.params import load_params

    params = load_params(params_file)
    dirs = [Path(d) for d in campaigns] if campaigns else discover_campaigns(registry)
    if not dirs:
        raise CampaignError(registry, None, "no campaigns (give campaigns, or a registry that lists some)")
    summary = process_lab.with_options(task_runner=task_runner_for(dask_address))(
        [str(d) for d in dirs], results_root, params, max_concurrent_cameras=max_concurrent_cameras,
        evaluate=evaluate, progress=False, resume=resume)
    failed = {n: c for n, c in summary["campaigns"].items() if c["status"] != "ok"}
    if failed:
        raise RuntimeError(f"{len(failed)} of {summary['n_campaigns']} campaigns failed ("
                           + "; ".join(f"{n} at {c['failed_step']}: {c['error']}" for n, c in failed.items())
                           + f"); see {Path(results_root) / SUMMARY_NAME}")
    return summary

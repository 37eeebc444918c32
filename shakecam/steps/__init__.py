"""The pipeline's steps, each from files to files, and their one registry.

Each step module (``shakecam.steps.<name>``) reads what the steps before it wrote under the
results folder (:mod:`shakecam.layout`) and writes its own outputs atomically, so any step
can be rerun alone. The numerical work lives in the library modules; a step only loads,
calls and writes. Prefect tasks (``tasks/steps.py``) wrap the step functions one to one;
dvc.yaml's stages and the lab flow's resume (flows/lab.py) read :data:`STEPS` for what a
step reads (parameters, code) and writes, and a test checks dvc.yaml against it.

Importing this package imports no step: the registry names modules, it does not load them.
"""

from __future__ import annotations

import ast
import importlib
from dataclasses import dataclass
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]

#: every params.yaml section of the pipeline (metrics.json records them all: provenance)
PIPELINE_SECTIONS = ("detect", "sync", "restore", "measure", "smooth", "sysid", "metrics")


@dataclass(frozen=True)
class Step:
    """One pipeline step: where its function lives, what it reads and what it writes."""

    name: str
    module: str  # the step module (or, for the report, the library module that is the step)
    function: str
    params: tuple[str, ...]  # the params.yaml sections it reads
    outputs: tuple[str, ...]  # relative to the results folder (a folder: every file in it)

    def load(self):
        """The step's function (imports its module)."""
        return getattr(importlib.import_module(self.module), self.function)

    def code_files(self) -> list[Path]:
        """The shakecam source files the step runs: its module and every shakecam module it
        imports, transitively (lazy imports inside functions included), and shakecam/params.py,
        whose defaults the command line merges into every step's parameters."""
        return sorted({*code_files(self.module), PACKAGE / "params.py"})


STEPS: dict[str, Step] = {s.name: s for s in (
    Step("detect", "shakecam.steps.detect", "detect_step", ("detect",), ("stages/detect",)),
    Step("sync", "shakecam.steps.sync", "sync_step", ("sync",), ("sync.json", "poses.json")),
    Step("restore", "shakecam.steps.restore", "restore_step", ("detect", "restore"), ("stages/restore",)),
    Step("measure", "shakecam.steps.measure", "measure_step", ("measure",), ("detections", "stages/measure")),
    Step("smooth", "shakecam.steps.smooth", "smooth_step", ("smooth",), ("displacement.parquet", "stages/smooth")),
    Step("sysid", "shakecam.steps.sysid", "sysid_step", ("sysid",), ("modal.json", "stages/sysid")),
    Step("metrics", "shakecam.steps.metrics", "metrics_step", PIPELINE_SECTIONS, ("metrics.json",)),
    Step("report", "shakecam.report", "build_report", (), ("report.html",)),
)}

#: the steps after detection, in pipeline order (each reads the files of the ones before it)
MERGE_STEPS: tuple[str, ...] = ("sync", "restore", "measure", "smooth", "sysid")


def _module_file(name: str) -> Path | None:
    """``shakecam.a.b`` -> its source file (module or package), None when not one of ours."""
    parts = name.split(".")
    if parts[0] != "shakecam":
        return None
    base = PACKAGE.parent.joinpath(*parts)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path) -> set[str]:
    """Absolute names of the modules a source file imports (also inside functions)."""
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                mod = ".".join([*base, *([node.module] if node.module else [])])
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # "from . import clocks"
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def code_files(module: str) -> list[Path]:
    """The source files of ``module`` and of every shakecam module it imports, transitively;
    a module's package ``__init__`` counts (Python runs it first)."""
    files: set[Path] = set()
    todo = [module]
    while todo:
        name = todo.pop()
        f = _module_file(name)
        if f is None or f in files:
            continue
        files.add(f)
        todo.extend(imported_modules(f))
        parent = name.rpartition(".")[0]
        if parent:
            todo.append(parent)
    return sorted(files)

"""The code's structure: no import cycles, and dvc.yaml's stages depend on the code they run
(the step registry, shakecam.steps.STEPS, is the one source of what a step reads and writes)."""

from __future__ import annotations

from pathlib import Path

import yaml

from shakecam.steps import MERGE_STEPS, STEPS, Step, code_files, imported_modules

REPO = Path(__file__).resolve().parents[1]
PROJECT_PACKAGES = ("shakecam", "flows", "tasks")

#: dvc.yaml stage -> the registry steps its command runs (evaluate: metrics, then the report)
STAGE_STEPS = {"detect": ("detect",), "sync": ("sync",), "restore": ("restore",), "measure": ("measure",),
               "smooth": ("smooth",), "sysid": ("sysid",), "evaluate": ("metrics", "report")}
#: the stages outside the pipeline: the library module each one's command runs
STAGE_MODULES = {"simulate": "shakecam.simulate", "lab-simulate": "shakecam.simulate",
                 "dataset": "shakecam.deblur.dataset", "train-deblur": "shakecam.deblur.train"}


def _project_modules() -> dict[str, Path]:
    mods = {}
    for pkg in PROJECT_PACKAGES:
        for p in (REPO / pkg).rglob("*.py"):
            parts = list(p.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = p
    return mods


def _import_graph() -> dict[str, set[str]]:
    mods = _project_modules()
    graph = {}
    for name, path in mods.items():
        deps = set()
        for target in imported_modules(path):
            while target and target not in mods:  # "shakecam.io.read_json" -> "shakecam.io"
                target = target.rpartition(".")[0]
            # a package importing its own submodules, or a module its own package, is no cycle
            if target and target != name and not name.startswith(target + ".") \
                    and not target.startswith(name + "."):
                deps.add(target)
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    """Lazy imports inside functions count: they are cycles all the same, only deferred."""
    assert _cycles(_import_graph()) == []


def test_library_never_imports_the_orchestration():
    graph = _import_graph()
    for name, deps in graph.items():
        if name.startswith("shakecam"):
            assert not {d for d in deps if d.split(".")[0] in ("flows", "tasks")}, name


def _covered(path: Path, deps: list[str]) -> bool:
    rel = path.relative_to(REPO).as_posix()
    return any(rel == d or rel.startswith(d.rstrip("/") + "/") for d in deps)


def _stages() -> dict[str, dict]:
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    return {name: (body["do"] if "foreach" in body else body) for name, body in stages.items()}


def test_every_stage_depends_on_the_code_it_runs():
    missing = {}
    for name, body in _stages().items():
        base = name.removeprefix("lab-")
        if base in STAGE_STEPS:
            files = sorted({f for s in STAGE_STEPS[base] for f in STEPS[s].code_files()})
        elif name in STAGE_MODULES:
            files = code_files(STAGE_MODULES[name])
        else:
            continue  # lab-import: a copy, no code
        lost = [f.relative_to(REPO).as_posix() for f in files if not _covered(f, body.get("deps", []))]
        if lost:
            missing[name] = lost
    assert not missing, f"dvc.yaml stages lacking deps on code they run: {missing}"


def test_stages_read_and_write_what_the_registry_says():
    stages = _stages()
    for base, steps in STAGE_STEPS.items():
        for name in (base, f"lab-{base}"):
            body = stages[name]
            params = {p for s in steps for p in STEPS[s].params}
            assert set(body.get("params", [])) == params, (name, "params")
            outs = [next(iter(o)) if isinstance(o, dict) else o for o in body.get("outs", []) + body.get("metrics", [])]
            prefix = "${results}/" if name == base else "data/results/${item}/"
            assert sorted(o.removeprefix(prefix) for o in outs) == sorted(o for s in steps for o in STEPS[s].outputs), \
                (name, "outs")


def test_registry_modules_hold_their_functions():
    for step in STEPS.values():
        assert callable(step.load()), step.name
    assert set(MERGE_STEPS) <= set(STEPS)
    assert isinstance(STEPS["detect"], Step)


def test_code_files_follow_lazy_imports():
    files = {f.relative_to(REPO).as_posix() for f in STEPS["metrics"].code_files()}
    # metrics_step imports fill, evaluate and modal inside the function
    assert {"shakecam/steps/metrics.py", "shakecam/fill.py", "shakecam/evaluate.py", "shakecam/modal.py",
            "shakecam/smooth.py", "shakecam/params.py", "shakecam/steps/__init__.py", "shakecam/__init__.py"} <= files
    assert "shakecam/detect.py" not in files

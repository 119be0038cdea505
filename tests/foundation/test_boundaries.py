"""Package boundaries: a service imports only `vlnav.common`, itself and third-party libraries; the project's
code is imported under the `vlnav` name only (the wheel installs nothing else); no two modules import each other.

Only the orchestration code (`services/stack/`, `services/experiments/`, `services/datasets/`,
`services/deploy/`, `services/bench/`, the top-level `services/*.py` modules: the CLI, status, router, the
command registry) may import services, each layer only those under it (LAYERS), and `common/` imports no
service at all.

Each service has a public face, `services/<svc>/__init__.py`: its `__all__` names what the service offers,
imported lazily (PEP 562) so that importing the face loads nothing heavy. Outside the service only the face
is imported (`from vlnav.services.encoder import load_encoder`, `from vlnav.services import encoder`), never a
submodule (`vlnav.services.encoder.backends`) nor a name the face does not export. Where "outside" ends: the
service's own folder, and its own unit tests, `tests/<svc>/` for `services/<svc>/` (they test the internals,
and some monkeypatch a submodule's attributes), may reach its submodules; every other test (those of other
services included), the orchestrators (`services/stack/`, `experiments/`, `datasets/`, `deploy/`, `bench/`,
`services/*.py`), `vlnav/*.py`, `docker/*.py` and `scripts/*.py` use the face only. The CLI imports the
modules named in services/registry.py by name, which is registration, not an import this rule covers.
"""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SERVICES = ("sim", "expert", "encoder", "learner", "evaluator", "recorder")


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in a file, `from a import b` giving both a and a.b."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            out += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return out


def violations(package_dir: Path, allowed_services: set[str]) -> list[str]:
    bad = []
    for path in sorted(package_dir.rglob("*.py")):
        for line, module in imported_modules(path):
            parts = module.split(".")
            if parts[0] in ("common", "services"):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {module} outside the vlnav package")
                continue
            if parts[:2] == ["vlnav", "services"] and len(parts) > 2 and parts[2] not in allowed_services:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    return sorted(set(bad))


@pytest.mark.parametrize("service", SERVICES)
def test_a_service_imports_only_common_and_itself(service: str) -> None:
    assert violations(ROOT / "services" / service, {service}) == []


def test_common_imports_no_service() -> None:
    assert violations(ROOT / "common", set()) == []


LAYERS = {
    "stack": {"stack"},
    "experiments": {"stack", "experiments"},
    "datasets": {"stack", "datasets"},
    "deploy": {"stack", "deploy"},
    "bench": {"stack", "experiments", "bench"},
}
"""What each orchestration package may import beside the services and the command registry: the stack
(describing, launching and tracking services) sits under the experiments, the datasets and the deployments,
which import none of each other; the benchmarks time the stack and the experiments."""


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_the_orchestration_layers_import_only_downwards(package: str) -> None:
    assert violations(ROOT / "services" / package, {*LAYERS[package], *SERVICES, "registry"}) == []


def test_the_checker_sees_a_cross_import(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text(
        "from vlnav.services.sim import worker\nimport vlnav.services.encoder.backends\nimport common.task\n"
    )
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        # vlnav.services.sim, vlnav.services.sim.worker, vlnav.services.encoder..., the top-level common.task
        assert len(violations(pkg, {"expert"})) == 4
    finally:
        ROOT = saved


_CODE_IN_A_STRING = re.compile(r"(?:^|[;\n]|\bpython3? -c ['\"])\s*(?:from|import) (?:common|services)\b")


def code_strings_by_folder_name(path: Path) -> list[str]:
    """Python code held in a string constant (a `python -c` line, a child's script, a container's entrypoint)
    that imports the project by its folder names."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and _CODE_IN_A_STRING.search(node.value):
            out.append(f"{path.relative_to(ROOT)}:{node.lineno} runs {node.value.strip().splitlines()[0][:60]!r}")
    return out


def test_no_code_in_a_string_imports_the_project_by_its_folder_names() -> None:
    folders = [ROOT / d for d in ("common", "services", "tests", "scripts", "docker")]
    this = Path(__file__).resolve()  # its own examples of what it refuses
    paths = [path for d in folders for path in sorted(d.rglob("*.py")) if path.resolve() != this]
    assert [v for path in paths for v in code_strings_by_folder_name(path)] == []


def test_the_string_check_sees_a_child_script(tmp_path: Path) -> None:
    global ROOT
    (tmp_path / "m.py").write_text(
        "CODE = 'import os; from services.recorder.service import x'\n"
        "LINES = ['import sys', 'from common import bus']\n"
        "DOC = 'the services of common use; from vlnav.common import bus'\n"
    )
    saved, ROOT = ROOT, tmp_path
    try:
        assert len(code_strings_by_folder_name(tmp_path / "m.py")) == 2
    finally:
        ROOT = saved


def test_nothing_imports_the_project_by_its_folder_names() -> None:
    """`common` and `services` are folders of the checkout, not installed packages: an import by those names
    would work only where the repository root happens to be on sys.path."""
    everywhere = [ROOT / d for d in ("common", "services", "tests", "scripts", "docker")]
    bad = [
        v
        for d in everywhere
        for v in violations(d, {"sim", "expert", "encoder", "learner", "evaluator", "recorder", "stack", "bench"})
        if "outside the vlnav package" in v
    ]
    assert bad == []


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return "vlnav." + ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_lines(tree: ast.AST) -> set[int]:
    """Lines inside ``if TYPE_CHECKING:`` blocks: imports for annotations only, never run."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            for child in node.body:
                lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the project's modules it imports anywhere in the file (functions included: a circle there
    still ties the two modules together), annotations-only imports left out. ``from pkg import sub`` is an
    edge to the submodule, not to the package."""
    files = {_module_name(p, root): p for base in ("common", "services") for p in (root / base).rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for name, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        typing_only = _type_checking_lines(tree)
        for node in ast.walk(tree):
            if getattr(node, "lineno", 0) in typing_only:
                continue
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                subs = [f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in files]
                targets = subs if len(subs) == len(node.names) else [node.module, *subs]
            graph[name].update(t for t in targets if t in files and t != name)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Groups of modules that import each other, directly or round a loop (strongly connected components)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_two_modules_import_each_other() -> None:
    assert circles(import_graph(ROOT)) == []


def test_the_circle_check_sees_a_loop_inside_a_function(tmp_path: Path) -> None:
    pkg = tmp_path / "services" / "demo"
    pkg.mkdir(parents=True)
    (tmp_path / "common").mkdir()
    (pkg / "a.py").write_text("from vlnav.services.demo import b\n")
    (pkg / "b.py").write_text("def f():\n    from vlnav.services.demo.c import g\n")
    (pkg / "c.py").write_text("import vlnav.services.demo.a\ndef g(): ...\n")
    (pkg / "d.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from vlnav.services.demo import a\n"
    )
    assert circles(import_graph(tmp_path)) == [
        ["vlnav.services.demo.a", "vlnav.services.demo.b", "vlnav.services.demo.c"]
    ]


def face_exports(root: Path, service: str) -> set[str]:
    """The names ``services/<service>/__init__.py`` lists in its ``__all__`` (read, not imported)."""
    tree = ast.parse((root / "services" / service / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return set(ast.literal_eval(node.value))
    return set()


def _outside_code(root: Path) -> list[Path]:
    """Every file the face rule looks at: services/ and tests/ (each file's own service left to it), vlnav/*.py,
    docker/*.py, scripts/*.py."""
    paths = [p for d in ("services", "tests") for p in sorted((root / d).rglob("*.py"))]
    paths += [p for d in ("vlnav", "docker", "scripts") for p in sorted((root / d).glob("*.py"))]
    return paths


def past_a_face(root: Path) -> list[str]:
    """file:line of every import of a service's submodule, or of a name its face does not export, from outside
    the service (its own folder and its own tests folder, tests/<svc>/)."""
    exports = {s: face_exports(root, s) for s in SERVICES if (root / "services" / s / "__init__.py").exists()}
    bad = []
    for path in _outside_code(root):
        rel = path.relative_to(root)
        home = rel.parts[1] if len(rel.parts) > 2 and rel.parts[0] in ("services", "tests") else None
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            found: list[str] = []
            if isinstance(node, ast.Import):
                found = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                parts = node.module.split(".")
                if len(parts) == 3 and parts[:2] == ["vlnav", "services"] and parts[2] in exports:
                    found = [f"{node.module}.{a.name}" for a in node.names if a.name not in exports[parts[2]]]
                else:
                    found = [node.module]
            for module in found:
                parts = module.split(".")
                if parts[:2] == ["vlnav", "services"] and len(parts) > 3 and parts[2] in exports and parts[2] != home:
                    bad.append(f"{rel}:{node.lineno} imports {module} past the face of {parts[2]}")
    return sorted(set(bad))


def test_outside_a_service_only_its_face_is_imported() -> None:
    assert past_a_face(ROOT) == []


def test_the_face_check_sees_an_import_past_a_face(tmp_path: Path) -> None:
    for folder in ("services/sim", "services/stack", "tests/sim", "tests/stack", "scripts"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "services/sim/__init__.py").write_text('__all__ = ["SimWorker"]\n')
    (tmp_path / "services/sim/worker.py").write_text("from vlnav.services.sim.config import SimConfig\n")
    (tmp_path / "services/stack/m.py").write_text(
        "from vlnav.services.sim import SimWorker\n"  # the face: fine
        "from vlnav.services import sim\n"  # the face as a module: fine
        "from vlnav.services.sim.worker import SimWorker\n"
        "def f():\n    import vlnav.services.sim.config\n"
        "from vlnav.services.sim import service\n"  # a submodule, not an export
    )
    (tmp_path / "tests/sim/test_own.py").write_text("from vlnav.services.sim.worker import SimWorker\n")
    (tmp_path / "tests/stack/test_other.py").write_text("from vlnav.services.sim.worker import SimWorker\n")
    (tmp_path / "scripts/s.py").write_text("from vlnav.services.sim import _private\n")
    assert past_a_face(tmp_path) == [
        "scripts/s.py:1 imports vlnav.services.sim._private past the face of sim",
        "services/stack/m.py:3 imports vlnav.services.sim.worker past the face of sim",
        "services/stack/m.py:5 imports vlnav.services.sim.config past the face of sim",
        "services/stack/m.py:6 imports vlnav.services.sim.service past the face of sim",
        "tests/stack/test_other.py:1 imports vlnav.services.sim.worker past the face of sim",
    ]


@pytest.mark.parametrize("service", SERVICES)
def test_every_name_a_face_exports_resolves(service: str) -> None:
    face = importlib.import_module(f"vlnav.services.{service}")
    assert set(face.__all__) == face_exports(ROOT, service) and set(face.__all__) == set(face._WHERE)
    # A name equal to a submodule's would be replaced by the submodule once that is imported.
    submodules = {p.stem if p.is_file() else p.name for p in (ROOT / "services" / service).iterdir()}
    assert set(face.__all__) & submodules == set()
    assert [name for name in face.__all__ if getattr(face, name, None) is None] == []


def test_importing_the_faces_loads_nothing_heavy() -> None:
    heavy = ("torch", "numpy", "mujoco", "transformers", "zenoh", "matplotlib", "gymnasium")
    code = (
        "import sys\n"
        + "".join(f"import vlnav.services.{s}\n" for s in SERVICES)
        + f"print(sorted(m for m in {heavy!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"

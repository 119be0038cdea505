"""Count the places of a git revision that state a command's parameter a second time (issue #15).

    .venv/bin/python scripts/count_restated.py REV [--list]

Reads the revision with `git ls-tree` and `git show` (no checkout), from the repository this is run in. A
parameter's first statement is its config field (or, before the configs, its function parameter); what is
counted is every further statement, in four categories:

- option: a hand-written option declaration, `typer.Option(...)` / `typer.Argument(...)` (or the bare names
  imported from typer) or argparse's `add_argument(...)`, with a literal flag or help text. A call built from
  variables (common/cli.py deriving the options from the fields) writes no parameter by hand.
- copy: a keyword copy of a parameter in the command, CLI, stack and launcher modules (`commands.py`,
  `*_commands.py`, `cli.py`, `services/stack/` and the experiments, datasets and deploy packages split out
  of it, and the paths those stack modules had before commit 26020d1 moved them): the value is a name or attribute chain ending in the keyword itself (`name=name`,
  `name=args.name`, `name=self.cfg.name`), or a parameter of the enclosing function or an attribute chain on
  one (`num_envs=envs`, `num_envs=settings.envs`). Calls of the option machinery (typer, `opt`, `field`,
  `Command`) are not copies.
- flag: a `"--flag"` string literal in non-test Python outside the declarations above and outside a field's
  `opt(...)` metadata (where the config itself names its flag or aliases): command lines built by hand, and
  option names written again in messages.
- compose: a flag in a compose.yaml `command` that nothing checks; a revision whose
  tests/cluster/test_compose_config.py parses every command through the CLI against the stack description
  (`config_of_argv`) checks all but the services the description lists in NOT_VLNAV_COMMANDS.

Each is one statement; `lines` counts the distinct source lines they start on (the older code kept a whole
config call on one long line, so it has fewer lines than statements). Not counted: tests, this script, positional copies
(`sims(cfg.run, cfg.driver, ...)`), and a helper's parameter list that repeats config fields
(services/stack/description.py's `sims`). Flags in shell scripts are shown apart (`sh`), outside the total.
`--list` prints every counted place.
"""

from __future__ import annotations

import argparse
import ast
import re
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import PurePosixPath

import yaml

FLAG = re.compile(r"^--[a-z0-9]([a-z0-9-]*[a-z0-9])?(/--[a-z0-9][a-z0-9-]*)?$")
SH_FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
DECLARATIONS = {"Option", "Argument", "add_argument"}
METADATA = {"opt"}
MACHINERY = DECLARATIONS | METADATA | {"Parameter", "field", "Command", "add_typer", "command", "callback", "Typer"}
OLD_STACK_PATHS = {
    # what commit 26020d1 ("structure: ...") renamed into services/stack/
    "services/evaluator/compare.py",
    "services/evaluator/stack.py",
    "services/evaluator/launcher.py",
    "services/evaluator/pipeline.py",
    "services/evaluator/probe.py",
    "services/expert/evaluate.py",
    "services/recorder/reencode.py",
}
ORCHESTRATION_DIRS = ("services/stack/", "services/experiments/", "services/datasets/", "services/deploy/")
"""services/stack/ and the packages commit d8de655 (structure step 2) split out of it: counted as before."""
CATEGORIES = ("option", "copy", "flag", "compose")
SELF = "scripts/count_restated.py"
"""This counter: its own options and git flags would count from the revision that adds it."""


def git(*args: str) -> str:
    return subprocess.run(["git", *args], check=True, capture_output=True, text=True).stdout


def is_test(path: str) -> bool:
    p = PurePosixPath(path)
    return p.parts[0] == "tests" or p.name.startswith("test_") or p.name == "conftest.py"


def is_command_module(path: str) -> bool:
    name = PurePosixPath(path).name
    return (
        name in ("commands.py", "cli.py")
        or name.endswith("_commands.py")
        or path.startswith(ORCHESTRATION_DIRS)
        or path in OLD_STACK_PATHS
    )


def callee(call: ast.Call) -> str:
    f = call.func
    return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""


def is_literal(node: ast.expr) -> bool:
    return isinstance(node, ast.JoinedStr) or (isinstance(node, ast.Constant) and isinstance(node.value, str))


def chain_end(node: ast.expr) -> str | None:
    """``x`` of a name ``x`` or an attribute chain ``a.b.x``; None for anything else."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute) and chain_end(node.value) is not None:
        return node.attr
    return None


def python_places(path: str, source: str) -> list[tuple[str, int, str]]:
    """(category, line, what) of each restatement in one Python file."""
    tree = ast.parse(source, filename=path)
    places: list[tuple[str, int, str]] = []
    inside: set[int] = set()  # ids of the constants within declarations and opt(...) metadata
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = callee(node)
        if name in DECLARATIONS or name in METADATA:
            inside.update(id(n) for n in ast.walk(node) if isinstance(n, ast.Constant))
        if name in DECLARATIONS:
            helps = [k.value for k in node.keywords if k.arg == "help" and is_literal(k.value)]
            if any(is_literal(a) for a in node.args) or helps:
                first = next((a.value for a in node.args if isinstance(a, ast.Constant)), "help=...")
                places.append(("option", node.lineno, f"{name}({first!r}, ...)"))
    if is_command_module(path):
        places += copies(tree)
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and FLAG.match(node.value)
            and id(node) not in inside
        ):
            places.append(("flag", node.lineno, node.value))
    return places


def root(node: ast.expr) -> str | None:
    while isinstance(node, ast.Attribute):
        node = node.value
    return node.id if isinstance(node, ast.Name) else None


def copies(tree: ast.Module) -> list[tuple[str, int, str]]:
    """The keyword copies of a parameter in one module (see the module docstring)."""
    found: dict[int, tuple[str, int, str]] = {}

    def visit(node: ast.AST, params: frozenset[str]) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            params = frozenset(x.arg for x in [*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg] if x)
        if isinstance(node, ast.Call) and callee(node) not in MACHINERY:
            for k in node.keywords:
                end = chain_end(k.value)
                if k.arg is not None and end is not None and (end == k.arg or root(k.value) in params):
                    found[id(k)] = ("copy", k.value.lineno, f"{k.arg}={ast.unparse(k.value)}")
        for child in ast.iter_child_nodes(node):
            visit(child, params)

    visit(tree, frozenset())
    return list(found.values())


def compose_places(rev: str, files: set[str]) -> tuple[list[tuple[str, int, str]], list[str]]:
    """Unchecked compose flags, and the services whose flags a test checks."""
    compose = yaml.safe_load(git("show", f"{rev}:compose.yaml"))
    checked: set[str] = set()
    test = "tests/cluster/test_compose_config.py"
    if test in files and "config_of_argv" in git("show", f"{rev}:{test}"):
        skipped: set[str] = set()
        description = "services/stack/description.py"
        for node in ast.walk(ast.parse(git("show", f"{rev}:{description}"))):
            if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "NOT_VLNAV_COMMANDS" for t in node.targets
            ):
                skipped = set(ast.literal_eval(node.value))
        checked = set(compose["services"]) - skipped
    places = []
    for name, svc in compose["services"].items():
        if name in checked:
            continue
        for arg in svc.get("command") or []:
            if isinstance(arg, str) and FLAG.match(arg):
                places.append(("compose", 0, f"{name}: {arg}"))
    return places, sorted(checked)


def shell_places(source: str) -> list[tuple[int, str]]:
    found = []
    for i, line in enumerate(source.splitlines(), 1):
        code = line.split("#", 1)[0] if not line.lstrip().startswith("#") else ""
        found += [(i, m) for m in SH_FLAG.findall(code)]
    return found


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rev", help="the git revision to count")
    ap.add_argument("--list", action="store_true", help="print every counted place")
    args = ap.parse_args()
    rev = git("rev-parse", "--short", args.rev).strip()
    files = set(git("ls-tree", "-r", "--name-only", rev).split())
    counted: dict[str, list[tuple[str, int, str]]] = defaultdict(list)
    shell: dict[str, list[tuple[int, str]]] = {}
    for path in sorted(files):
        if is_test(path) or path == SELF:
            continue
        if path.endswith(".py"):
            for cat, line, what in python_places(path, git("show", f"{rev}:{path}")):
                counted[cat].append((path, line, what))
        elif path.endswith(".sh"):
            if found := shell_places(git("show", f"{rev}:{path}")):
                shell[path] = found
    checked: list[str] = []
    if "compose.yaml" in files:
        places, checked = compose_places(rev, files)
        counted["compose"] = [("compose.yaml", line, what) for _, line, what in places]
    if args.list:
        for cat in CATEGORIES:
            for path, line, what in counted[cat]:
                print(f"{cat:8} {path}:{line}  {what}")
    total = lines = 0
    print(f"revision {rev}")
    for cat in CATEGORIES:
        n = len(counted[cat])
        distinct = len({(p, ln) for p, ln, _ in counted[cat]}) if cat != "compose" else n
        total, lines = total + n, lines + distinct
        by_file = Counter(p for p, _, _ in counted[cat]).most_common(3)
        top = ", ".join(f"{p} {c}" for p, c in by_file)
        print(f"  {cat:8} {n:5} statements {distinct:5} lines   ({top})")
    print(f"  {'total':8} {total:5} statements {lines:5} lines")
    if checked:
        print(f"  compose commands checked against the stack description: {len(checked)} services")
    sh = sum(len(v) for v in shell.values())
    print(f"  sh       {sh:5} flags in shell scripts (not in the total: {', '.join(sorted(shell))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The import direction of the packages, read from the source (docs/DESIGN.md Sec. 8).

shared/ at the bottom; replay/, learner/ and actor/ beside one another, never importing one
another, except `replay.client` (the replay's client, itself importing only shared/); explain/
above them, bench/ above that, launch/ on top. Every import counts, inside functions too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYER = {"shared": 0, "replay": 1, "learner": 1, "actor": 1, "explain": 2, "bench": 3,
         "launch": 4}
ROLES = {"replay", "learner", "actor"}
CLIENT = "replay.client"  # the one module of a role that the other roles may import


def _modules() -> list[Path]:
    return sorted(p for pkg in LAYER for p in (ROOT / pkg).rglob("*.py"))


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every absolute import of one of our packages in `path`."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # `from replay import client` imports replay.client
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names
                                     if (ROOT / node.module.replace(".", "/") / f"{a.name}.py")
                                     .exists()]
        else:
            continue
        out += [(node.lineno, n) for n in names if n.split(".")[0] in LAYER]
    return out


def _package(path: Path) -> str:
    return path.relative_to(ROOT).parts[0]


def _violations() -> list[str]:
    bad = []
    for path in _modules():
        own = _package(path)
        me = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        for line, mod in _imports(path):
            target = mod.split(".")[0]
            if target == own:
                continue
            ok = LAYER[target] < LAYER[own]
            if own in ROLES and target in ROLES:
                ok = mod == CLIENT
            if me == CLIENT:
                ok = target == "shared"
            if not ok:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {own}/ imports {mod}")
    return bad


def test_every_import_goes_down_the_layers():
    assert _violations() == []


def test_no_import_cycles_between_packages():
    graph: dict[str, set[str]] = {pkg: set() for pkg in LAYER}
    for path in _modules():
        for _, mod in _imports(path):
            if mod.split(".")[0] != _package(path):
                graph[_package(path)].add(mod.split(".")[0])
    # replay.client is imported by actor/ and learner/, and imports shared/ only: the edge
    # actor -> replay is no way back to actor unless replay imports actor, which is checked
    state: dict[str, int] = {}

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for m in graph[n]:
            if state.get(m) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*stack, n, m]))
            if m not in state:
                visit(m, [*stack, n])
        state[n] = 2

    for n in graph:
        if n not in state:
            visit(n, [])


@pytest.mark.parametrize("role", sorted(ROLES))
def test_roles_import_no_other_role_but_the_replay_client(role):
    for path in (ROOT / role).rglob("*.py"):
        for line, mod in _imports(path):
            target = mod.split(".")[0]
            assert target == role or target not in ROLES or mod == CLIENT, \
                f"{path.relative_to(ROOT)}:{line} imports {mod}"


def test_the_checker_sees_imports_inside_functions(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from actor.mcts import BatchedMCTS\n    import learner.loop\n")
    assert [m for _, m in _imports(src)] == ["actor.mcts", "learner.loop"]


def test_atomic_writes_and_socket_options_live_in_one_place():
    """Temp-file-then-rename and the socket hygiene are shared.files and shared.sockets only."""
    import re

    root = Path(__file__).resolve().parents[1]
    rename = re.compile(r"os\.replace\(|\.replace\(\s*(self\.)?\w*(path|dir)\w*\s*/|tmp\.replace\(")
    opts = re.compile(r"setsockopt\(zmq\.(SNDHWM|RCVHWM|LINGER|HEARTBEAT_\w+|RECONNECT_IVL\w*),")
    for path in root.rglob("*.py"):
        rel = path.relative_to(root).as_posix()
        if rel.split("/")[0] in (".venv", "tests", "build") or rel.startswith("."):
            continue
        text = path.read_text()
        if rel != "shared/files.py":
            assert not rename.search(text), f"{rel}: an atomic write of its own (use shared.files)"
        # bench/pipeline.py's raw ZeroMQ sockets are the bare baseline it measures against
        if rel not in ("shared/sockets.py", "bench/pipeline.py"):
            assert not opts.search(text), f"{rel}: socket options of its own (use shared.sockets)"


# ----------------------------------------------------------------------------------------------
# Imports inside functions: at the top of the module unless something forces otherwise
# ----------------------------------------------------------------------------------------------

_CLI = "launch/cli.py"
_LAZY_SUBCOMMAND = "each bench is loaded only by `lucidzero bench` asking for it"
_EXPLAIN_CMD = ("launch.cli's parser imports this module for every command; explain/ loads "
                "matplotlib and PyAV, which only the explain and play commands need")
_PIPELINE_TORCH = ("spawned children (_raw_router, _weights_follower) import bench.pipeline: "
                   "torch stays out of them")

# (file, module imported inside a function) -> why it is not at the top of the module
LAZY_IMPORTS: dict[tuple[str, str], str] = {
    ("shared/metrics.py", "torch.utils.tensorboard"):
        "slow; only where TensorBoard is written, the CSV side is used without torch",
    ("shared/metrics.py", "tensorboard.compat.proto.summary_pb2"):
        "TensorBoard only where it is written, as SummaryWriter",
    ("shared/process.py", "torch"): "after OMP_NUM_THREADS is set, which torch reads on import",
    ("shared/weights.py", "torch"):
        "the weights wire is torch-free; bench pipeline's weights follower never loads torch",
    ("bench/pipeline.py", "shared.models"): _PIPELINE_TORCH,
    ("bench/pipeline.py", "torch"): _PIPELINE_TORCH,
    ("bench/pipeline.py", "actor.self_play"): _PIPELINE_TORCH,
    ("bench/pipeline.py", "learner.trainer"): _PIPELINE_TORCH,
    (_CLI, "bench.render"): _LAZY_SUBCOMMAND,
    (_CLI, "bench.learner"): _LAZY_SUBCOMMAND,
    (_CLI, "bench.replay_restart"): _LAZY_SUBCOMMAND,
    (_CLI, "bench.pipeline"): _LAZY_SUBCOMMAND,
    (_CLI, "bench.dynamics_fit"): _LAZY_SUBCOMMAND,
    (_CLI, "bench.search"): _LAZY_SUBCOMMAND,
    (_CLI, "explain.pictures"): "matplotlib only for the learner, the role that draws",
    (_CLI, "explain.play"): "matplotlib and PyAV only for the evaluator, the role that films",
    ("launch/inline.py", "explain.play"): "explain/ (matplotlib) only for runs that film",
    ("launch/explain.py", "torch"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.common"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.curves"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.imagine"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.latent"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.tree"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.ranking"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.play"): _EXPLAIN_CMD,
    ("launch/explain.py", "explain.report"): _EXPLAIN_CMD,
    ("launch/play.py", "torch"): _EXPLAIN_CMD,
    ("launch/play.py", "explain.common"): _EXPLAIN_CMD,
    ("launch/play.py", "explain.play"): _EXPLAIN_CMD,
}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports_in_functions(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import inside a function body of `path` (any module, ours or
    not; `if TYPE_CHECKING:` blocks left out). `import a.b` gives a.b, `from a.b import c` a.b."""
    out: list[tuple[int, str]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                children: list[ast.AST] = list(child.orelse)  # the `else:` runs
            else:
                children = [child]
            for c in children:
                if isinstance(c, ast.Import) and in_function:
                    out.extend((c.lineno, a.name) for a in c.names)
                elif isinstance(c, ast.ImportFrom) and in_function:
                    out.append((c.lineno, "." * c.level + (c.module or "")))
                else:
                    visit(c, in_function or isinstance(
                        c, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(ast.parse(path.read_text(), str(path)), False)
    return out


def test_imports_inside_functions_are_the_listed_ones():
    found: dict[tuple[str, str], int] = {}
    for path in _modules():
        for line, mod in _imports_in_functions(path):
            found.setdefault((path.relative_to(ROOT).as_posix(), mod), line)
    new = [f"{f}:{line}: import of {m} inside a function (move it to the top of the module, "
           f"or list it in LAZY_IMPORTS with the reason)"
           for (f, m), line in sorted(found.items()) if (f, m) not in LAZY_IMPORTS]
    gone = [f"{f}: {m} is no longer imported inside a function (drop it from LAZY_IMPORTS)"
            for f, m in sorted(LAZY_IMPORTS) if (f, m) not in found]
    assert not new + gone, "\n".join(new + gone)
    assert all(reason.strip() for reason in LAZY_IMPORTS.values())


def test_the_lazy_import_checker_sees_nested_imports_only(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "import os\n"
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    import numpy\n"
        "def f():\n"
        "    import torch.nn\n"
        "    if TYPE_CHECKING:\n"
        "        from actor import mcts\n"
        "    def g():\n"
        "        from .sibling import x\n"
        "class C:\n"
        "    def m(self):\n"
        "        from shared.config import load_config\n"
        "if __name__ == '__main__':\n"
        "    import json\n")
    assert _imports_in_functions(src) == [(6, "torch.nn"), (10, ".sibling"),
                                          (13, "shared.config")]

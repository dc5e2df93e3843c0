"""The package's shape: nothing set on import, every entry point configured the same way, and an
import graph without cycles, private names or in-function imports of our own modules."""

from __future__ import annotations

import ast
import collections
import os
import pathlib
import subprocess
import sys

import psi0_jax
from psi0_jax.runs import cli

PACKAGE = pathlib.Path(psi0_jax.__file__).parent
# Optional or heavy third-party modules that may be imported inside a function, so that a
# command that never plots, renders or compares against brax never pays for them.
LAZY_IMPORTS_ALLOWED = ("matplotlib", "tensorboardX", "imageio_ffmpeg", "OpenGL", "mujoco.egl",
                        "mujoco.osmesa", "mujoco.rendering", "brax.training.agents",
                        "mujoco_playground", "safetensors", "tokenizers", "jinja2", "PIL",
                        "av", "websockets", "msgpack", "torch", "transformers", "h5py")


def _modules() -> dict[str, pathlib.Path]:
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        modules[name] = path
    return modules


def _imports(path: pathlib.Path) -> list[tuple[ast.AST, bool]]:
    """Every import statement in a file, with whether it sits inside a function body."""
    tree = ast.parse(path.read_text(), filename=str(path))
    nested = {id(node) for func in ast.walk(tree)
              if isinstance(func, ast.FunctionDef | ast.AsyncFunctionDef)
              for node in ast.walk(func) if isinstance(node, ast.Import | ast.ImportFrom)}
    return [(node, id(node) in nested) for node in ast.walk(tree)
            if isinstance(node, ast.Import | ast.ImportFrom)]


def _targets(node: ast.AST, modules: dict[str, pathlib.Path]) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    return [base] + [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in modules]


def test_import_sets_nothing_in_the_process_environment():
    env = {k: v for k, v in os.environ.items() if k != "PJRT_NPROC"}
    code = "import os, psi0_jax.runs.cli; print(os.environ.get('PJRT_NPROC', 'unset'))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == "unset"


def test_configure_process_sizes_the_cpu_pool_unless_the_environment_does():
    code = ("import os; from psi0_jax.runs.cli import configure_process; configure_process(); "
            "print(os.environ['PJRT_NPROC'])")
    env = {k: v for k, v in os.environ.items() if k != "PJRT_NPROC"}
    expected = str(max(cli.MIN_CPU_POOL_THREADS, os.cpu_count() or 1))
    for extra, want in (({}, expected), ({"PJRT_NPROC": "3"}, "3")):
        out = subprocess.run([sys.executable, "-c", code], env={**env, **extra},
                             capture_output=True, text=True, check=True, timeout=120)
        assert out.stdout.strip() == want


def test_importing_mjx_through_the_package_prints_nothing():
    out = subprocess.run([sys.executable, "-c", "import psi0_jax.envs.base"],
                         capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout == ""


def test_every_entry_point_starts_through_run_main():
    for name, path in _modules().items():
        source = path.read_text()
        if 'if __name__ == "__main__":' in source:
            tail = source.split('if __name__ == "__main__":', 1)[1]
            assert "run_main(" in tail, f"{name}: its __main__ block must call run_main(main)"


def test_no_import_cycles_private_names_or_in_function_imports_of_our_modules():
    modules = _modules()
    graph: dict[str, set[str]] = collections.defaultdict(set)
    problems = []
    for name, path in modules.items():
        for node, nested in _imports(path):
            targets = _targets(node, modules)
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("psi0_jax"):
                for alias in node.names:
                    if alias.name.startswith("_") and f"{node.module}.{alias.name}" not in modules:
                        problems.append(f"{name}: imports private {node.module}.{alias.name}")
            for target in targets:
                if nested and not target.startswith(LAZY_IMPORTS_ALLOWED):
                    problems.append(f"{name}:{node.lineno}: imports {target} inside a function")
                if target in modules and target != name and not name.startswith(target + "."):
                    graph[name].add(target)
    state: dict[str, int] = {}

    def visit(module: str, stack: list[str]) -> None:
        state[module] = 1
        stack.append(module)
        for child in sorted(graph[module]):
            if state.get(child) == 1:
                problems.append("cycle: " + " -> ".join(stack[stack.index(child):] + [child]))
            elif child not in state:
                visit(child, stack)
        stack.pop()
        state[module] = 2

    for module in sorted(modules):
        if module not in state:
            visit(module, [])
    assert not problems, "\n".join(problems)


def test_a_user_error_is_one_line_and_exit_status_1():
    code = ("from psi0_jax.runs.cli import run_main\n"
            "def main():\n    raise ValueError('optim.learning_rate: expected > 0, got -1')\n"
            "run_main(main)\n")
    env = {k: v for k, v in os.environ.items() if k != cli.TRACEBACK_ENV}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 1
    assert out.stderr.strip() == "error: optim.learning_rate: expected > 0, got -1"

"""The package's dependency rules, read from the import statements of its source files.

- `model/` (the network's parts) imports only the standard library, the numeric and Hugging Face libraries
  (`MODEL_LIBRARIES`), its siblings and the conversation format of `language/`.
- `envs/` and `datagen/` (simulation, recording) import no model, policy, training or inference code.
- Nothing outside `tools/` imports `tools/`, and nothing imports `tests/` or `benchmarks/`.
- No import cycle between the package's modules, counting imports inside functions too.
- `import lerobot_mantis` registers the policy, env and processor step and does nothing else: it sets no
  environment variable and loads neither the model nor the simulators' tools.

Imports under `if TYPE_CHECKING:` are annotations only: the layer rules do not count them, the cycle check does
(a module that names another's type still depends on it).
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE_ROOT = Path(__file__).parents[1] / "src" / "lerobot_mantis"
PACKAGE = "lerobot_mantis"
MODEL_LIBRARIES = {
    "torch",
    "torchvision",
    "transformers",
    "diffusers",
    "tokenizers",
    "huggingface_hub",
    "numpy",
    "PIL",
}
MODEL_CODE = ("model", "modeling_mantis", "processor_mantis", "training", "inference", "checkpoint", "tools")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking_block(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def imported_modules(path: Path, annotations: bool = False, source: str | None = None) -> set[str]:
    """Every module `path` (or `source` standing in for its text) imports at run time, plus its annotation-only
    imports with `annotations` (absolute names; relative imports resolved)."""
    tree = ast.parse(path.read_text() if source is None else source)
    blocks = [] if annotations else [b for b in ast.walk(tree) if _is_type_checking_block(b)]
    skipped = {id(n) for block in blocks for n in ast.walk(block)}
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            if module != module_name(path):
                found.add(module)
            # `from package import submodule` imports the submodule
            found.update(
                f"{module}.{alias.name}" for alias in node.names if _is_module(f"{module}.{alias.name}")
            )
    return found


def _is_module(name: str) -> bool:
    if not name.startswith(PACKAGE):
        return False
    path = PACKAGE_ROOT.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


def package_graph(annotations: bool = False) -> dict[str, set[str]]:
    """Module -> the package modules it imports (with `annotations`, also those it imports for type hints)."""
    return {
        module_name(path): {m for m in imported_modules(path, annotations) if _is_module(m)}
        for path in sorted(PACKAGE_ROOT.rglob("*.py"))
    }


def without_parents(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """`graph` less the edges to a module's own parent packages, which every submodule import loads implicitly
    (so they are no cycle of their own)."""
    return {m: {i for i in imports if not m.startswith(f"{i}.")} for m, imports in graph.items()}


def rule_violations(graph: dict[str, set[str]], third_party: dict[str, set[str]]) -> list[str]:
    """One line per broken rule: `importer -> imported (rule)`."""

    def area(module: str) -> str:
        return module.split(".")[1] if module.count(".") else ""

    problems = []
    for module, imports in graph.items():
        for imported in imports:
            if area(module) == "model" and area(imported) not in ("model", "language"):
                problems.append(f"{module} -> {imported} (model parts import only model/ and language/)")
            if area(module) in ("envs", "datagen") and area(imported) in MODEL_CODE:
                problems.append(f"{module} -> {imported} (envs and datagen import no model code)")
            if area(imported) == "tools" and area(module) != "tools":
                problems.append(f"{module} -> {imported} (only tools/ imports tools/)")
        for name in third_party[module]:
            top = name.split(".")[0]
            if top in ("tests", "benchmarks", "conftest"):
                problems.append(f"{module} -> {name} (the package never imports tests or benchmarks)")
            if area(module) == "model" and top not in MODEL_LIBRARIES | set(sys.stdlib_module_names) | {
                PACKAGE
            }:
                problems.append(f"{module} -> {name} (model parts import only {sorted(MODEL_LIBRARIES)})")
    return sorted(problems)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules (first == last), or None."""
    state: dict[str, str] = {}
    stack: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = "open"
        stack.append(module)
        for imported in sorted(graph.get(module, ())):
            if state.get(imported) == "open":
                return stack[stack.index(imported) :] + [imported]
            if imported not in state and (cycle := visit(imported)):
                return cycle
        state[module] = "done"
        stack.pop()
        return None

    for module in sorted(graph):
        if module not in state and (cycle := visit(module)):
            return cycle
    return None


def test_the_package_keeps_its_dependency_rules():
    graph = package_graph()
    third_party = {
        module_name(path): {m for m in imported_modules(path) if not m.startswith(PACKAGE)}
        for path in sorted(PACKAGE_ROOT.rglob("*.py"))
    }
    assert "lerobot_mantis.model.backbone" in graph and "lerobot_mantis.tools.push" in graph
    assert rule_violations(graph, third_party) == []
    assert find_cycle(without_parents(package_graph(annotations=True))) is None


def test_the_cycle_check_counts_an_annotation_only_import():
    # The training stages are data the config reads; a type hint naming the policy there would close a circle
    # (policy -> stages -> policy) that no run-time import shows.
    stages = PACKAGE_ROOT / "training" / "stages.py"
    planted = stages.read_text() + (
        "\nfrom typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from lerobot_mantis.modeling_mantis import MantisPolicy\n"
    )
    for annotations, cycle_found in ((False, False), (True, True)):
        graph = package_graph(annotations)
        graph[module_name(stages)] = {
            m for m in imported_modules(stages, annotations, source=planted) if _is_module(m)
        }
        assert (find_cycle(without_parents(graph)) is not None) == cycle_found


def test_the_rules_catch_a_broken_one():
    graph = {
        "lerobot_mantis.model.backbone": {
            "lerobot_mantis.tools.push",
            "lerobot_mantis.language.conversations",
        },
        "lerobot_mantis.datagen.record": {"lerobot_mantis.modeling_mantis"},
        "lerobot_mantis.tools.push": {"lerobot_mantis.model.backbone"},
    }
    third_party = {m: set() for m in graph} | {"lerobot_mantis.model.backbone": {"lerobot", "torch"}}
    assert rule_violations(graph, third_party) == [
        "lerobot_mantis.datagen.record -> lerobot_mantis.modeling_mantis (envs and datagen import no model code)",
        "lerobot_mantis.model.backbone -> lerobot (model parts import only "
        "['PIL', 'diffusers', 'huggingface_hub', 'numpy', 'tokenizers', 'torch', 'torchvision', 'transformers'])",
        "lerobot_mantis.model.backbone -> lerobot_mantis.tools.push (model parts import only model/ and language/)",
        "lerobot_mantis.model.backbone -> lerobot_mantis.tools.push (only tools/ imports tools/)",
    ]
    assert find_cycle(graph) == [
        "lerobot_mantis.model.backbone",
        "lerobot_mantis.tools.push",
        "lerobot_mantis.model.backbone",
    ]


@pytest.mark.parametrize("package", ["lerobot_mantis", "lerobot_policy_mantis"])
def test_importing_registers_and_does_nothing_else(package):
    code = (
        # the libraries the registration needs set variables of their own (TORCHINDUCTOR_CACHE_DIR, PYGAME_...)
        "import os, sys, gymnasium, lerobot.configs.policies, lerobot.envs.configs, lerobot.processor, "
        "lerobot.optim.optimizers; before = dict(os.environ); "
        f"import {package}; "
        "from lerobot.configs.policies import PreTrainedConfig; from lerobot.envs.configs import EnvConfig; "
        "from lerobot.processor import ProcessorStepRegistry; "
        "assert 'mantis' in PreTrainedConfig.get_known_choices(); assert 'fetch' in EnvConfig.get_known_choices(); "
        "assert 'mantis_gripper_binarizer' in ProcessorStepRegistry.list(); "
        "assert dict(os.environ) == before, set(os.environ.items()) ^ set(before.items()); "
        "loaded = sorted(m for m in sys.modules if m.startswith(('lerobot_mantis.model', "
        "'lerobot_mantis.modeling_mantis', 'lerobot_mantis.tools', 'lerobot_mantis.datagen'))); "
        "assert not loaded, loaded"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]

"""The import structure: no circle, and no import from a lower layer to a higher one (README "Where things go").

Imports are read with `ast` from the source files, function-level imports included (a lazy import is still a
dependency), so nothing is imported to check them.
"""

import ast
import os

from tests.support.cli_runs import REPO

# Bottom to top. A module belongs to the first layer with a prefix it matches (a prefix is a module or package
# name); it may import modules of its own layer and of the layers below.
LAYERS = (
    (
        "base",
        (
            "pcjax",  # the package's __init__ (platform setup)
            "pcjax.platform",
            "pcjax.limits",
            "pcjax.files",
            "pcjax.runlog",
            "pcjax.cli",
            "pcjax.conv_geometry",
            "pcjax.geometry",
            "pcjax.pose",
            "pcjax.backbones",
            "pcjax.detections",
            "pcjax.drawing",
        ),
    ),
    ("kernels", ("pcjax.onednn", "pcjax.nn")),
    (
        "model",
        (
            "pcjax.resnet",
            "pcjax.head",
            "pcjax.model",
            "pcjax.losses",
            "pcjax.metrics",
            "pcjax.fold",
            "pcjax.moco",
            "pcjax.checkpoint",
            "pcjax.step_export",
            "pcjax.train_step",
        ),
    ),
    ("data", ("pcjax.data", "pcjax.datasets", "pcjax.inference", "pcjax.report")),
    ("references", ("reference",)),  # independent torch versions, for tests, benchmarks and pcjax.convert's checks
    ("tasks", ("pcjax.evaluation", "pcjax.config", "pcjax.convert", "pcjax.pretrain.weights")),
    ("runs", ("pcjax.training", "pcjax.protocols", "pcjax.mcap")),
    ("pretraining", ("pcjax.pretrain",)),
    ("experiments", ("pcjax.experiments",)),
    ("tools", ("convert", "benchmarks", "train", "evaluate")),
)
PACKAGES = ("pcjax", "convert", "reference", "benchmarks")
SCRIPTS = ("train", "evaluate")


def module_files() -> dict:
    """{module name: source path} of the project's packages and the two scripts."""
    found = {name: os.path.join(REPO, f"{name}.py") for name in SCRIPTS}
    for package in PACKAGES:
        for folder, _, files in os.walk(os.path.join(REPO, package)):
            for file in files:
                if file.endswith(".py"):
                    relative = os.path.relpath(os.path.join(folder, file), REPO)[:-3].replace(os.sep, ".")
                    found[relative.removesuffix(".__init__")] = os.path.join(folder, file)
    return found


def imported_modules(name: str, path: str, known: dict) -> set:
    """The project modules that the module `name` imports anywhere in its source (the nearest known module of
    each import; `from package import module` names the module)."""
    package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    targets = set()
    for node in ast.walk(ast.parse(open(path, encoding="utf-8").read(), path)):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            targets.add(base)
            targets.update(f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in known)
    resolved = set()
    for target in targets:
        while target and target not in known:
            target = target.rpartition(".")[0]
        if target and target != name and not name.startswith(target + "."):  # a package's own parents
            resolved.add(target)
    return resolved


def layer_of(name: str) -> int:
    """Index in LAYERS of the first layer with a prefix that `name` matches."""
    for index, (_, prefixes) in enumerate(LAYERS):
        if any(name == p or name.startswith(p + ".") for p in prefixes if p != "pcjax"):
            return index
        if name == "pcjax" and "pcjax" in prefixes:
            return index
    raise AssertionError(f"{name} is in no layer of LAYERS: add it")


def import_graph() -> dict:
    known = module_files()
    return {name: imported_modules(name, path, known) for name, path in known.items()}


def cycle_in(graph: dict) -> list:
    """One circle of imports as [a, b, ..., a], or [] when there is none (depth-first search)."""
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == "open":
                return stack[stack.index(target) :] + [target]
            if target not in state and (found := visit(target)):
                return found
        stack.pop()
        state[node] = "done"
        return []

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return []


def test_no_module_imports_a_higher_layer():
    graph = import_graph()
    upward = [
        f"{name} ({LAYERS[layer_of(name)][0]}) imports {target} ({LAYERS[layer_of(target)][0]})"
        for name, targets in sorted(graph.items())
        for target in sorted(targets)
        if layer_of(target) > layer_of(name)
    ]
    assert not upward, "\n".join(upward)


def test_there_is_no_circle_of_imports():
    cycle = cycle_in(import_graph())
    assert not cycle, " -> ".join(cycle)


def test_the_checks_see_what_they_check():
    graph = import_graph()
    assert {"pcjax.nn", "pcjax.conv_geometry"} <= graph["pcjax.resnet"] | graph["pcjax.nn"]
    assert "pcjax.model" in graph["pcjax.checkpoint"] and "pcjax.training" in graph["train"]
    assert cycle_in({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle_in({"a": {"b"}, "b": set()}) == []
    assert layer_of("pcjax.data.loader") > layer_of("pcjax.nn") > layer_of("pcjax.pose")

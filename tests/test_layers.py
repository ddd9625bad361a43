"""The package tree is the layer order: a module imports only from its own layer or the ones below.

Read from the source with `ast` (function-level imports included, since the package imports heavy
dependencies lazily), so the rule holds for every code path, not only for what an import runs.
"""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "geovla_jax"
# bottom -> top; a top-level module (the commands: demo, serve) sits above every package
LAYERS = ("shared", "configs", "data", "models", "sim", "checkpoints", "serving", "evaluation", "libero", "training")


def layer_of(module: str) -> int:
    parts = module.split(".")
    if len(parts) == 1:                       # geovla_jax/__init__.py: lazy names only, above all
        return len(LAYERS)
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else len(LAYERS)


def module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: pathlib.Path):
    """(line, imported geovla_jax module) for every import statement in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("geovla_jax"):
                    yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("geovla_jax"):
            if node.level:
                raise AssertionError(f"{path}:{node.lineno}: relative import")
            for alias in node.names:   # `from geovla_jax import evaluation` imports geovla_jax.evaluation
                yield node.lineno, (f"{node.module}.{alias.name}" if node.module == "geovla_jax" else node.module)


def test_every_package_is_a_named_layer():
    packages = sorted(p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists())
    assert packages == sorted(LAYERS), "a new package needs its place in LAYERS (and docs/architecture.md)"


def test_no_module_imports_a_layer_above_it():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        name = module_name(path)
        for line, target in imports_of(path):
            if layer_of(target) > layer_of(name):
                upward.append(f"{path.relative_to(PACKAGE.parent)}:{line} ({name}) imports {target}")
    assert not upward, "imports that run upward:\n" + "\n".join(upward)


@pytest.mark.parametrize("importer,target,ok", [
    ("geovla_jax.models.llama", "geovla_jax.shared.parallel", True),
    ("geovla_jax.models.geovla", "geovla_jax.serving.inference_form", False),
    ("geovla_jax.training.loop", "geovla_jax.evaluation", True),
    ("geovla_jax.sim.tools.expert_report", "geovla_jax.evaluation.suite_eval", False),
    ("geovla_jax.demo", "geovla_jax.training.loop", True),
])
def test_the_rule_itself(importer, target, ok):
    assert (layer_of(target) <= layer_of(importer)) is ok


@pytest.mark.parametrize("old,new", [
    ("geovla_jax.policy", "geovla_jax.serving.policy"),
    ("geovla_jax.geometry", "geovla_jax.shared.geometry"),
    ("geovla_jax.diffusion", "geovla_jax.models.diffusion"),
    ("geovla_jax.weights.openvla", "geovla_jax.checkpoints.openvla"),
    ("geovla_jax.serve", "geovla_jax.serving.server"),
])
def test_the_flat_layouts_import_paths_are_the_new_modules_themselves(old, new):
    import importlib
    assert importlib.import_module(old) is importlib.import_module(new)


def test_old_from_imports_and_the_public_names_resolve():
    from geovla_jax import GeoVLAPolicy, evaluate, geometry, train
    from geovla_jax.evaluation.suite_eval import evaluate as evaluate_
    from geovla_jax.serving.policy import GeoVLAPolicy as policy_
    from geovla_jax.shared import geometry as geometry_
    from geovla_jax.training.loop import train as train_
    from geovla_jax.weights import openvla
    assert (GeoVLAPolicy, evaluate, geometry, train) == (policy_, evaluate_, geometry_, train_)
    assert openvla.load_vlm.__module__ == "geovla_jax.checkpoints.openvla"

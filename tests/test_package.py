"""The package's shape: public names resolve, and layers import only downwards."""

import ast
from pathlib import Path

import pytest

import sheafpolicy

PACKAGE = Path(sheafpolicy.__file__).parent
#: data flows one way: a module may import its own layer and the layers before it
LAYERS = ["graph", "sheaf", "testing", "nn", "policy", "envs", "data", "train", "evaluate", "cli"]


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "sheafpolicy" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in LAYERS else None


@pytest.mark.parametrize("name", sheafpolicy.__all__)
def test_public_names_resolve(name):
    assert getattr(sheafpolicy, name) is not None


def test_lower_layers_never_import_higher_ones():
    violations = []
    for path in PACKAGE.rglob("*.py"):
        own = _layer("sheafpolicy." + ".".join(path.relative_to(PACKAGE).with_suffix("").parts))
        if own is None:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                target = _layer(name)
                if target is not None and LAYERS.index(target) > LAYERS.index(own):
                    violations.append(f"{path.relative_to(PACKAGE)} ({own}) imports {name} ({target})")
    assert not violations, "\n".join(violations)


def test_importing_the_sheaf_core_does_not_import_the_heavy_layers():
    import subprocess
    import sys

    code = "import sys, sheafpolicy; print(sorted(m for m in ('torch_geometric', 'diffusers', 'mujoco') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"

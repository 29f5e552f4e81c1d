"""Repository promises: CI runs the README's test command; the packages keep their layering."""

import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _readme_commands():
    return re.findall(r"```bash\n(.*?)\n```", (ROOT / "README.md").read_text(), flags=re.S)


def test_ci_runs_the_readme_test_command():
    commands = _readme_commands()
    test_cmd = next(c for c in commands if "pytest" in c)
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd in ci, "the last line of .ci/run must be the README's test command"


#: what each layer's library code may import (the project's own top-level names); imports inside
#: functions count as well. Data flows one way: systems -> train -> checkpoint -> certify ->
#: certificate -> reports; the plumbing module sits below everything, experiments above.
LAYERS = {
    "adaptcert.plumbing": {"adaptcert"},
    # where jobs run (process pool or Ray): plumbing-level, imports none of the packages either
    "adaptcert.executors": {"adaptcert.plumbing"},
    "systems": {"systems", "adaptcert.plumbing"},
    "train": {"train", "systems", "adaptcert.plumbing"},
    "certify": {"certify", "systems", "adaptcert.plumbing"},
    "reports": {"reports", "certify", "train", "systems", "adaptcert.plumbing"},
    "experiments": {"experiments", "reports", "train", "certify", "systems", "adaptcert.plumbing", "adaptcert.executors"},
}
#: command-line entry points: they wire the layers together (certify.run reads checkpoints and
#: renders reports, the report commands load checkpoints), so they may import across
CLIS = {"certify.run", "certify.gate", "certify.check", "certify.sweep", "train.run", "train.adapt", "train.experiments",
        "reports.certificate",
        "reports.compare", "experiments.run", "systems.__main__", "adaptcert.cli", "adaptcert.__main__"}
OURS = {"adaptcert", "systems", "train", "certify", "reports", "experiments", "benchmarks"}


def _modules():
    for pkg in OURS:
        for path in sorted((ROOT / pkg).glob("*.py")):
            name = f"{pkg}.{path.stem}" if path.stem != "__init__" else pkg
            yield name, path


def _imports(path: pathlib.Path, name: str) -> set[str]:
    """Every project module a file imports, at any depth (inside functions too), absolute names."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against the module's package
                base = name.split(".")[: -node.level] if not path.name == "__init__.py" else name.split(".")[: len(name.split(".")) - node.level + 1]
                mods = [".".join(base + ([node.module] if node.module else []))]
            else:
                mods = [node.module or ""]
        else:
            continue
        out |= {m for m in mods if m.split(".")[0] in OURS}
    return out


def _layer(module: str) -> str | None:
    for layer in sorted(LAYERS, key=len, reverse=True):
        if module == layer or module.startswith(layer + "."):
            return layer
    return None


def _allowed(target: str, allowed: set[str]) -> bool:
    return any(target == a or target.startswith(a + ".") for a in allowed)


def test_layering_map():
    problems = []
    for name, path in _modules():
        layer = _layer(name)
        if name in CLIS or layer is None:  # entry points (and the benchmark scripts) wire the layers together
            continue
        for target in _imports(path, name):
            if not _allowed(target, LAYERS[layer]):
                problems.append(f"{path.relative_to(ROOT)} ({layer}) imports {target}")
    assert not problems, "layering broken:\n" + "\n".join(sorted(problems))


def test_plumbing_imports_no_package():
    tree = ast.parse((ROOT / "adaptcert" / "plumbing.py").read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not {m.split(".")[0] for m in names} & (OURS - {"adaptcert"}), names


def test_no_sys_path_tricks():
    for name, path in _modules():
        assert "sys.path" not in path.read_text(), f"{path.relative_to(ROOT)} edits sys.path"


def test_layering_test_sees_function_level_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from train.checkpoint import load\n    import reports.html\n")
    assert _imports(probe, "certify.probe") == {"train.checkpoint", "reports.html"}

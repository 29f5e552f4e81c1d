"""Repository promises: CI runs the README's test command; the packages keep their layering."""

import ast
import pathlib
import re

from tests.helpers import ROOT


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


#: the test folders, one per package (tests/cli: the command lines, bad input and the interfaces;
#: tests/repository: these promises), tests/helpers the code they share, tests/data their files
TEST_FOLDERS = {"systems", "train", "bounds", "search", "certificate", "kernels", "check", "reports", "cli", "repository",
                "helpers", "data"}


def test_the_tests_mirror_the_packages():
    """Every test module lies in one of the folders above, each a package (tests are imported as
    tests.<folder>.<module>); shared code lives in tests/helpers, and a test module imports another
    only from its own folder."""
    tests = ROOT / "tests"
    assert {p.name for p in tests.iterdir() if p.is_dir() and p.name != "__pycache__"} == TEST_FOLDERS
    assert not list(tests.glob("test_*.py")), "test modules belong in a folder of their package"
    for folder in TEST_FOLDERS - {"data"}:
        assert (tests / folder / "__init__.py").is_file(), folder
    assert (tests / "__init__.py").is_file() and (tests / "conftest.py").is_file()
    problems = []
    for path in sorted(tests.rglob("test_*.py")):
        folder = path.parent.name
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for m in names:
                parts = m.split(".")
                if parts[0] == "tests" and parts[1:2] != ["helpers"] and parts[1:2] != [folder]:
                    problems.append(f"{path.relative_to(ROOT)} imports {m}")
                if parts[0].startswith("test_") or parts[0] == "conftest":
                    problems.append(f"{path.relative_to(ROOT)} imports {m} (not as tests.<folder>.<module>)")
    assert not problems, "\n".join(problems)


def test_the_markers_are_registered_and_strict():
    """The markers the tests use are registered in pyproject.toml ([tool.pytest.ini_options]), with
    --strict-markers, so a mistyped marker is an error rather than a test silently left in the inner loop."""
    import tomllib

    opts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert "--strict-markers" in opts["addopts"].split() and opts["testpaths"] == ["tests"]
    assert {m.split(":")[0] for m in opts["markers"]} == {"slow", "browser", "ray"}

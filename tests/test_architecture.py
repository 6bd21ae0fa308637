"""The one-way architecture: a module imports only the layers before it; importing the package has no side effects."""

import ast
import re
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "seqplanes"

# layer of each top-level piece (docs/architecture.md); a module may import layers <= its own
LAYERS = {
    "types": 0, "geometry": 0, "errors": 0, "validate": 0, "samples": 0, "progress": 0,
    "__init__": 6,  # the package only re-exports the job API (seqplanes.reconstruct_folder), lazily
    "synth": 1, "datasets": 1, "io.frames": 1, "io.atomic": 1, "features": 1, "io.paths": 1,
    "io.sequence_folder": 1, "io.video": 1, "io.keyframes": 1,
    "model": 2,
    "train": 3, "eval.metrics": 3, "eval.plots": 3, "eval.tables": 3, "fusion": 3, "predictors": 3,
    "pipeline": 4,
    "io": 5, "eval": 5,
    "jobs": 6,  # one library call per job (reconstruct_folder, ...), what the CLI calls
    "cli": 7,
}
# pieces at the same layer that must not see each other
FORBIDDEN = {("fusion", "model"), ("fusion", "train"), ("fusion", "synth"), ("model", "synth"),
             ("model", "train"), ("pipeline", "train"), ("synth", "model")}


def layer_of(mod: str) -> tuple[str, int]:
    parts = mod.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in LAYERS:
            return key, LAYERS[key]
    raise AssertionError(f"module seqplanes.{mod} has no layer in tests/test_architecture.py")


def imports_of(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("seqplanes"):
            base = node.module.removeprefix("seqplanes").lstrip(".")
            if base:
                out.add(base)
                # ``from seqplanes.io import glb`` imports the module io.glb
                package = PKG.joinpath(*base.split("."))
                out.update(f"{base}.{a.name}" for a in node.names if package.joinpath(f"{a.name}.py").exists())
            else:
                out.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name.removeprefix("seqplanes.") for a in node.names if a.name.startswith("seqplanes."))
    return out


def test_imports_flow_one_way():
    bad = []
    for path in PKG.rglob("*.py"):
        mod = ".".join(path.relative_to(PKG).with_suffix("").parts)
        mod = mod.removesuffix(".__init__") if mod != "__init__" else mod
        key, level = layer_of(mod)
        for dep in imports_of(path):
            dkey, dlevel = layer_of(dep)
            top, dtop = key.split(".")[0], dkey.split(".")[0]
            if dlevel > level or (top, dtop) in FORBIDDEN:
                bad.append(f"seqplanes.{mod} (layer {level}) imports seqplanes.{dep} (layer {dlevel})")
    assert not bad, "\n".join(bad)

# the exporters of a Scene: each depends on Scene (and frames where it draws images), shared bits live in a neutral
# io helper (io.palette: colours and frustum size), never in another exporter
EXPORTERS = ("io.glb", "io.scene_json", "io.rerun_log", "io.preview", "io.colmap")


def test_exporters_do_not_import_each_other():
    bad = []
    for exporter in EXPORTERS:
        path = PKG.joinpath(*exporter.split(".")).with_suffix(".py")
        bad += [f"seqplanes.{exporter} imports seqplanes.{dep}" for dep in sorted(imports_of(path))
                if any(dep == other or dep.startswith(other + ".") for other in EXPORTERS if other != exporter)]
    assert not bad, "\n".join(bad)


def _flag_strings(tree: ast.AST) -> list[tuple[int, str]]:
    """String constants in ``raise`` statements and ``validate.*(value, name)`` calls that name a ``--flag``."""
    flag = re.compile(r"(?<![\w-])--[a-z]")
    roots = [n for n in ast.walk(tree) if isinstance(n, ast.Raise) or (
        isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and isinstance(n.func.value, ast.Name)
        and n.func.value.id == "validate")]
    return [(c.lineno, c.value) for r in roots for c in ast.walk(r)
            if isinstance(c, ast.Constant) and isinstance(c.value, str) and flag.search(c.value)]


def test_library_errors_name_parameters_not_flags():
    """Outside cli.py an error names the parameter (`max_frames`); cli.flag_message shows users the flag."""
    bad = [f"{path.relative_to(PKG)}:{line}: {text!r}" for path in PKG.rglob("*.py") if path.name != "cli.py"
           for line, text in _flag_strings(ast.parse(path.read_text()))]
    assert not bad, "\n".join(bad)


def test_import_has_no_side_effects():
    code = (
        "import logging, torch; n = torch.get_num_threads(); import importlib, pkgutil, seqplanes\n"
        "for m in pkgutil.walk_packages(seqplanes.__path__, 'seqplanes.'): importlib.import_module(m.name)\n"
        "assert torch.get_num_threads() == n, 'threads changed'\n"
        "assert not logging.getLogger().handlers, 'root logging handlers installed'\n"
        "assert not logging.getLogger('seqplanes').handlers, 'seqplanes handlers installed'\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def _returns_first_argument(fn: ast.FunctionDef | ast.Lambda) -> bool:
    args = fn.args.posonlyargs + fn.args.args
    if not args:
        return False
    if isinstance(fn, ast.Lambda):
        body = fn.body
    else:  # a docstring, then ``return iterable``
        statements = [s for s in fn.body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))]
        body = statements[0].value if len(statements) == 1 and isinstance(statements[0], ast.Return) else None
    return isinstance(body, ast.Name) and body.id == args[0].arg


def test_one_progress_identity():
    """A pass-through ``progress(iterable, desc=, total=)`` is defined once, ``seqplanes.progress.no_progress``."""
    found = []
    for path in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.Lambda) and _returns_first_argument(node):
                names = {a.arg for a in node.args.args + node.args.kwonlyargs}
                if {"desc", "total"} & names or node.args.kwarg is not None:
                    found.append(f"{path.relative_to(PKG)}:{node.lineno}")
    assert found == ["progress.py:20"], found

"""The one-way architecture: a module imports only the layers before it; importing the package has no side effects."""

import ast
import re
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "seqplanes"

# layer of each package and top-level module (docs/architecture.md, "Layers"): a module may import the layers up to
# its own; one entry per package, no module of a package has a layer of its own
LAYERS = {
    # the vocabulary: data types, geometry, errors, checks, the progress protocol, the sample schema, pycolmap's import,
    # the allocator's settings
    "types": 0, "geometry": 0, "errors": 0, "validate": 0, "samples": 0, "progress": 0, "colmap_runtime": 0,
    "allocator": 0,  # the C allocator's thresholds, set by the command line only
    "parallel": 0,  # a stage's independent jobs in forked processes (or threads)
    "io": 1,  # readers and writers of every file format (frames, videos, sequence folders, scenes, predictions)
    "features": 1,  # keypoints: SIFT, matching, two-view hypotheses, the pose rule, the focal length from matches
    "synth": 2, "datasets": 2,  # training and evaluation data: the synthetic engine, the public benchmarks
    "model": 2,  # the network
    "fusion": 3,  # pair predictions -> poses, plane tracks, world planes, meshes
    "train": 3,
    "pipeline": 4,  # predict -> fuse: the one place the stages are chained
    "eval": 5,  # metrics, benchmarks, trajectory errors
    "predictors": 6,  # what answers the Predictor protocol: the network, the oracle, the ground truth
    "jobs": 7,  # one library call per job (reconstruct_folder, ...), what the CLI calls
    "__init__": 7,  # the package only re-exports the job API (seqplanes.reconstruct_folder), lazily
    "cli": 8,
}
# pairs the layers allow that must not see each other: the two first stages, the data sources and the network, and
# what keeps fusion and the pipeline pure functions of predictions (no files, no network, no training data)
FORBIDDEN = {("io", "features"), ("features", "io"),
             ("synth", "model"), ("model", "synth"), ("datasets", "model"), ("model", "datasets"),
             ("synth", "datasets"), ("datasets", "synth"),
             ("fusion", "model"), ("fusion", "train"), ("fusion", "synth"), ("fusion", "datasets"), ("fusion", "io"),
             ("train", "fusion"),
             ("pipeline", "train"), ("pipeline", "model"), ("pipeline", "synth"), ("pipeline", "datasets"),
             ("pipeline", "io")}


def layer_of(mod: str) -> tuple[str, int]:
    key = mod.split(".")[0]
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
            if dlevel > level or (key, dkey) in FORBIDDEN:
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


def test_layers_are_by_package():
    """``LAYERS`` names packages and top-level modules only (no module of a package has a layer of its own), each of
    them exists, and every one of them has a layer."""
    pieces = {p.stem for p in PKG.glob("*.py")} | {p.name for p in PKG.iterdir() if (p / "__init__.py").is_file()}
    assert all("." not in key for key in LAYERS), sorted(k for k in LAYERS if "." in k)
    assert set(LAYERS) == pieces, (sorted(set(LAYERS) - pieces), sorted(pieces - set(LAYERS)))

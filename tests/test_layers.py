"""The layer contract: who may import what (checked on the source, with ast)."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "distga"
STDLIB_OK = {
    "__future__",
    "math",
    "dataclasses",
    "typing",
    "collections",
    "json",
    "time",
    "os",
    "sys",
    "pathlib",
}


def _imports(path: Path) -> set[str]:
    """The modules a module imports, anywhere in it (functions included), relative imports
    resolved inside distga: ``from . import x`` gives ``distga.x`` (a module, or a name of
    ``distga``, which no prefix rule confuses with another module)."""
    tree = ast.parse(path.read_text())
    package = path.relative_to(PKG.parent).parts[:-1]  # of a package's __init__, itself
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(package[: len(package) - node.level + 1])
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def test_the_import_reader_sees_every_form(tmp_path, monkeypatch):
    fake = tmp_path / "distga" / "sub"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("from . import x\n")
    (fake / "mod.py").write_text(
        "import a.b\nfrom . import y\nfrom .. import parallel\nfrom ..runlog import w\n"
        "def f():\n    from mpi4py import MPI\n"
    )
    monkeypatch.setattr(__import__(__name__), "PKG", tmp_path / "distga")
    assert _imports(fake / "__init__.py") == {"distga.sub", "distga.sub.x"}
    assert _imports(fake / "mod.py") == {
        "a.b",
        "distga.sub",
        "distga.sub.y",
        "distga",
        "distga.parallel",
        "distga.runlog",
        "distga.runlog.w",
        "mpi4py",
        "mpi4py.MPI",
    }


def _files(sub: str):
    return sorted((PKG / sub).rglob("*.py")) if (PKG / sub).is_dir() else [PKG / sub]


def test_model_imports_only_numpy_numba_and_itself():
    for f in _files("model"):
        for name in _imports(f):
            top = name.split(".")[0]
            assert top in {"numpy", "numba", "llvmlite"} | STDLIB_OK or name.startswith(
                "distga.model"
            ), (f.name, name)


def test_ga_knows_nothing_of_mpi_hdf5_or_the_model():
    for f in _files("ga") + _files("islands/migration.py") + _files("islands/streams.py"):
        for name in _imports(f):
            assert not name.startswith(
                ("mpi4py", "h5py", "distga.model", "distga.parallel", "distga.runlog")
            ), (f.name, name)
            # compiled loops live in ga/_kernels.py, which imports numpy and numba only
            # (with numba's IR builder llvmlite and ctypes, for the bit generator's calls)
            if name.startswith(("numba", "llvmlite")):
                assert f.name == "_kernels.py", f
    for name in _imports(PKG / "ga" / "_kernels.py"):
        assert name.split(".")[0] in {"numpy", "numba", "llvmlite", "ctypes", "__future__"}, name


def test_only_parallel_imports_mpi4py_and_only_runlog_imports_h5py():
    for f in PKG.rglob("*.py"):
        names = _imports(f)
        part = f.relative_to(PKG).parts[0]
        if any(n.startswith("mpi4py") for n in names):
            assert part == "parallel", f
        if any(n.startswith("h5py") for n in names):
            assert part == "runlog", f


def test_driver_and_cli_reach_mpi_only_through_the_parallel_layer():
    # the driver and what it runs know no MPI at all; the command starts it through
    # distga.parallel (``from . import parallel``), never through mpi4py itself
    for f in (
        PKG / "driver.py",
        PKG / "records.py",
        PKG / "outcome.py",
        PKG / "cache.py",
        PKG / "config.py",
        PKG / "islands",
    ):
        for g in _files(str(f.relative_to(PKG))):
            assert not any(n.startswith("distga.parallel") for n in _imports(g)), g
    for name in ("cli.py", "entry.py", "__main__.py"):
        names = _imports(PKG / name)
        assert not any(n.startswith("mpi4py") for n in names), name
    assert "distga.parallel" in _imports(PKG / "cli.py")


def _private_imports_across_packages(path: Path) -> list[str]:
    """``from M import _name`` where M belongs to another package than the module's own (a
    package may share its private modules and names among its own modules)."""
    parts = path.relative_to(PKG.parent).parts[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            base = list(parts[: len(parts) - node.level + 1])
            mod = ".".join(base + ([node.module] if node.module else []))
        else:
            mod = node.module or ""
        # the package M is part of: M itself where it is a folder, else its parent
        home = mod if (PKG.parent / mod.replace(".", "/")).is_dir() else mod.rpartition(".")[0]
        for a in node.names:
            if a.name.startswith("_") and not a.name.startswith("__") and home != ".".join(parts):
                out.append(f"{mod}.{a.name}")
    return out


def test_no_private_name_is_imported_from_another_package(tmp_path, monkeypatch):
    fake = tmp_path / "distga"
    (fake / "sub").mkdir(parents=True)
    (fake / "driver.py").write_text("")
    (fake / "sub" / "mod.py").write_text(
        "from ..driver import _hidden, shown\nfrom . import _kernels\nfrom .other import _own\n"
    )
    monkeypatch.setattr(__import__(__name__), "PKG", fake)
    assert _private_imports_across_packages(fake / "sub" / "mod.py") == ["distga.driver._hidden"]
    monkeypatch.undo()
    found = {
        str(f.relative_to(PKG)): _private_imports_across_packages(f) for f in PKG.rglob("*.py")
    }
    assert not any(found.values()), {k: v for k, v in found.items() if v}


MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
GENERATED = {"model/_block.py"}  # written by model/_codegen.py, checked equal to its output


def test_no_module_over_400_lines_and_no_function_over_60():
    modules, functions = {}, {}
    for f in sorted(PKG.rglob("*.py")):
        name = str(f.relative_to(PKG))
        if name in GENERATED:
            continue
        text = f.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            modules[name] = len(text.splitlines())
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    functions[f"{name}:{node.name}"] = lines
    assert not modules, modules
    assert not functions, functions


def test_the_mpi_layer_never_imports_the_run_log():
    for f in _files("parallel"):
        assert not any(n.startswith("distga.runlog") for n in _imports(f)), f

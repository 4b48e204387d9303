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
    """Top-level names imported by a module; relative imports resolved inside distga."""
    tree = ast.parse(path.read_text())
    rel = path.relative_to(PKG.parent).with_suffix("").parts
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = list(rel[: len(rel) - node.level])
                mod = ".".join(base + ([node.module] if node.module else []))
                out.add(mod)
            else:
                out.add(node.module)
    return out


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
    for f in _files("ga") + _files("islands/migration.py"):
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
    for f in (PKG / "driver.py", PKG / "cache.py", PKG / "config.py", PKG / "islands"):
        for g in _files(str(f.relative_to(PKG))):
            assert not any(n.startswith("distga.parallel") for n in _imports(g)), g

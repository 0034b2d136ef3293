"""The import layers of docs/design.md §2, checked on the source: each module imports only its own layer and the
layers its row allows, and every project import goes through the ``mpca`` namespace.

    contract    mpca.schemas.contract, mpca.schemas.vehicle           (nothing of the project)
    codec       mpca.schemas.wire, .frames, .mavlink_mpca, .keys, .generate    contract
    allocation  mpca.service.allocation.*                             contract (pure: no I/O, no clocks)
    runtime     mpca.service.allocator, .monitor, .packets            contract, codec, allocation
    transports  mpca.service.zenoh_session, .zenoh_transport, .mavlink_endpoint, .realtime
                                                                      contract, codec, runtime
    daemon      mpca.service.daemon, .rehearsal, .cli, .telemetry     everything below
    simulator   mpca.sim_client.*                                     everything below but the daemon
    tools       tools/*.py                                            everything
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = {"schemas": "mpca.schemas", "service": "mpca.service", "sim_client": "mpca.sim_client"}

LAYERS = {   # layer: (module prefixes, layers it may import besides its own)
    "contract": (("mpca.schemas.contract", "mpca.schemas.vehicle", "mpca.schemas"), ()),
    "codec": (("mpca.schemas.wire", "mpca.schemas.frames", "mpca.schemas.mavlink_mpca", "mpca.schemas.keys",
               "mpca.schemas.generate"),
              ("contract",)),
    "allocation": (("mpca.service.allocation",), ("contract",)),
    "runtime": (("mpca.service.allocator", "mpca.service.monitor", "mpca.service.packets"),
                ("contract", "codec", "allocation")),
    "transports": (("mpca.service.zenoh_session", "mpca.service.zenoh_transport", "mpca.service.mavlink_endpoint",
                    "mpca.service.realtime"),
                   ("contract", "codec", "runtime")),
    "daemon": (("mpca.service.daemon", "mpca.service.rehearsal", "mpca.service.cli", "mpca.service.telemetry",
                "mpca.service"),
               ("contract", "codec", "allocation", "runtime", "transports")),
    "simulator": (("mpca.sim_client",), ("contract", "codec", "allocation", "runtime", "transports")),
}
PURE_FORBIDDEN = {"socket", "threading", "time", "zenoh", "subprocess", "rerun", "logging"}


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    name = ".".join((FOLDERS[parts[0]],) + parts[1:])
    return name.removesuffix(".__init__")


def layer_of(module: str) -> str:
    """The layer whose longest prefix matches (a package's own ``__init__`` belongs to the package's layer)."""
    best = max(((prefix, layer) for layer, (prefixes, _) in LAYERS.items() for prefix in prefixes
                if module == prefix or module.startswith(prefix + ".")), key=lambda pl: len(pl[0]))
    return best[1]


def project_imports(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """(line, absolute module) of every import of the project in ``path``, relative imports resolved."""
    name = module_name(path, root).split(".")
    package = name if path.name == "__init__.py" else name[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            found += [(node.lineno, f"{base}.{alias.name}" if _is_module(f"{base}.{alias.name}", root) else base)
                      for alias in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in ("mpca", *FOLDERS)]


def _is_module(name: str, root: Path) -> bool:
    parts = name.split(".")
    if parts[0] != "mpca" or len(parts) < 3:
        return False
    folder = next(f for f, ns in FOLDERS.items() if ns == ".".join(parts[:2]))
    base = root / folder / Path(*parts[2:])
    return base.with_suffix(".py").exists() or (base / "__init__.py").exists()


def violations(path: Path, root: Path = ROOT) -> list[str]:
    """What ``path`` imports against the layers: one line per import outside its row or the namespace."""
    module = module_name(path, root)
    layer = layer_of(module)
    allowed = {layer, *LAYERS[layer][1]}
    found = []
    for line, name in project_imports(path, root):
        if not name.startswith("mpca."):
            found.append(f"{path.name}:{line} imports {name!r} outside the mpca namespace")
        elif layer_of(name) not in allowed:
            found.append(f"{module} ({layer}) imports {name} ({layer_of(name)}) at line {line}; "
                         f"{layer} may import {sorted(allowed)}")
    return found


SOURCES = sorted(p for folder in FOLDERS for p in (ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_each_module_imports_only_the_layers_below_it(path):
    assert violations(path) == []


@pytest.mark.parametrize("path", sorted((ROOT / "service" / "allocation").glob("*.py")), ids=lambda p: p.name)
def test_the_allocation_core_does_no_io(path):
    tree = ast.parse(path.read_text())
    names = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
             for alias in (node.names if isinstance(node, ast.Import) else [ast.alias(node.module or "")])}
    assert not names & PURE_FORBIDDEN, f"{path.name} imports {sorted(names & PURE_FORBIDDEN)}"


def test_the_layer_check_catches_an_upward_import_and_a_bare_package(tmp_path):
    core = tmp_path / "service" / "allocation"
    core.mkdir(parents=True)
    (tmp_path / "service" / "daemon.py").write_text("")
    (core / "bad.py").write_text("from ..daemon import AllocatorDaemon\nimport service.monitor\n"
                                 "from mpca.schemas.contract import Demand\n")
    found = violations(core / "bad.py", tmp_path)
    assert len(found) == 2
    assert "mpca.service.daemon (daemon)" in found[0] and "outside the mpca namespace" in found[1]

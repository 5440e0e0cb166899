"""The layering and the functional-core line: which package may import which, and zenoh and
pymunk only where the design allows."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ZENOH_ALLOWED = {"protocol/net.py", "agent/shell", "worldsim/process.py", "orchestrator"}
PYMUNK_ALLOWED = {"worldsim/physics.py"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module.split(".")[0])
    return names


def _allowed(rel: str, allowed: set[str]) -> bool:
    return any(rel == a or rel.startswith(a + "/") for a in allowed)


def test_zenoh_and_pymunk_stay_in_their_shells():
    offenders = []
    for pkg in ("agent", "worldsim", "protocol", "orchestrator"):
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            imports = _imports(path)
            if "zenoh" in imports and not _allowed(rel, ZENOH_ALLOWED):
                offenders.append(f"{rel} imports zenoh")
            if "pymunk" in imports and not _allowed(rel, PYMUNK_ALLOWED):
                offenders.append(f"{rel} imports pymunk")
    assert not offenders, offenders


def test_core_reads_no_clock_and_no_global_rng():
    offenders = []
    for path in (ROOT / "agent" / "core").rglob("*.py"):
        text = path.read_text()
        for bad in ("time.time(", "time.monotonic(", "np.random.seed", "np.random.rand", "random.random("):
            if bad in text:
                offenders.append(f"{path.name}: {bad}")
    assert not offenders, offenders


# package -> the project packages it must not import (protocol is below everything; the
# world and the agents never see each other; nothing imports the orchestrator)
FORBIDDEN = {
    "protocol": {"agent", "worldsim", "orchestrator"},
    "worldsim": {"agent", "orchestrator"},
    "agent": {"worldsim", "orchestrator"},
}


def test_packages_import_only_the_layers_below_them():
    offenders = []
    for pkg, forbidden in FORBIDDEN.items():
        for path in (ROOT / pkg).rglob("*.py"):
            bad = _imports(path) & forbidden
            if bad:
                offenders.append(f"{path.relative_to(ROOT).as_posix()} imports {', '.join(sorted(bad))}")
    assert not offenders, offenders


def test_each_subsystem_has_its_folder_and_a_reader_s_docstring():
    folders = {
        p.parent.relative_to(ROOT).as_posix()
        for pkg in ("agent", "protocol", "worldsim", "orchestrator")
        for p in (ROOT / pkg).rglob("__init__.py")
    }
    assert {
        "agent/core/slam",
        "agent/core/slam/matching",
        "agent/core/explore",
        "agent/core/meeting",
        "agent/core/align",
        "orchestrator/scoring",
        "orchestrator/bench",
    } <= folders
    for folder in sorted(folders):
        doc = ast.get_docstring(ast.parse((ROOT / folder / "__init__.py").read_text()))
        assert doc and 5 <= len(doc.splitlines()) <= 10, f"{folder}/__init__.py needs a 5-10 line docstring"
        assert "Entry" in doc, f"{folder}/__init__.py should name its entry function"

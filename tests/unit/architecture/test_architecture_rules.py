"""The architecture rules of docs/architecture.md, checked on the source: who may import whom."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
SERVICES = {  # package -> its folder under services/
    "cloud_audit": "cloud-audit",
    "mec_arbiter": "mec-arbiter",
    "rerun_bridge": "rerun-bridge",
    "sim_conductor": "sim-conductor",
    "vehicle_agent": "vehicle-agent",
}
IO_PACKAGES = {"zenoh", "sqlalchemy", "fastapi", "httpx", "rerun", "uvicorn", "psycopg", "alembic"}
PUBLIC_MODULE = "public"  # `<service>.public`: what tools of the mindcavs package may use in-process


def imported_modules(path: Path) -> set[str]:
    """Every absolute module name a file imports, at the top or inside a function."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def top(module: str) -> str:
    return module.split(".", 1)[0]


def service_files(package: str) -> list[Path]:
    return sorted((ROOT / "services" / SERVICES[package] / "src" / package).rglob("*.py"))


def test_every_service_folder_is_known_here():
    assert {p.name for p in (ROOT / "services").iterdir() if (p / "pyproject.toml").is_file()} == set(
        SERVICES.values()
    )


@pytest.mark.parametrize("package", sorted(SERVICES))
def test_a_service_imports_no_other_service_and_not_the_launcher(package):
    forbidden = (set(SERVICES) - {package}) | {"mindcavs"}
    found = {
        f"{path.relative_to(ROOT)}: {module}"
        for path in service_files(package)
        for module in imported_modules(path)
        if top(module) in forbidden
    }
    assert not found, "services import only mindcavs_proto and third-party packages:\n" + "\n".join(sorted(found))


@pytest.mark.parametrize("package", sorted(SERVICES))
def test_a_services_domain_imports_no_io(package):
    domain = [p for p in service_files(package) if "domain" in p.relative_to(ROOT).parts]
    found = {
        f"{path.relative_to(ROOT)}: {module}"
        for path in domain
        for module in imported_modules(path)
        if top(module) in IO_PACKAGES
    }
    assert not found, "domain/ is pure (no Zenoh, database, HTTP or Rerun):\n" + "\n".join(sorted(found))


def relative_imports(path: Path) -> set[str]:
    """Sibling modules a file imports with `from .x import ...` (at the top or inside a function)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            names.add(node.module.split(".", 1)[0])
    return names


def cycle_in(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the import graph (as a path of module names), or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path, node, nxt]
            if nxt in graph and state.get(nxt) is None and (found := visit(nxt, [*path, node])):
                return found
        state[node] = 2
        return None

    for start in sorted(graph):
        if state.get(start) is None and (found := visit(start, [])):
            return found
    return None


@pytest.mark.parametrize("package", sorted(SERVICES))
def test_a_services_domain_has_no_import_circle(package):
    folder = ROOT / "services" / SERVICES[package] / "src" / package / "domain"
    graph = {p.stem: relative_imports(p) for p in folder.glob("*.py") if p.stem != "__init__"}
    assert cycle_in(graph) is None, " -> ".join(cycle_in(graph) or [])


def test_the_marl_tools_use_services_through_their_public_modules_only():
    found = {
        f"{path.relative_to(ROOT)}: {module}"
        for path in sorted((ROOT / "src" / "mindcavs" / "marl").rglob("*.py"))
        for module in imported_modules(path)
        if top(module) in SERVICES and module != f"{top(module)}.{PUBLIC_MODULE}"
    }
    assert not found, "\n".join(sorted(found))


def test_a_circle_is_found():
    circle = {"arbiter": {"replay"}, "replay": {"arbiter"}, "context": set()}
    assert cycle_in(circle) == ["arbiter", "replay", "arbiter"]
    assert cycle_in({"arbiter": {"replay"}, "replay": {"context"}, "context": set()}) is None


def test_the_rules_see_a_violation(tmp_path):
    """The checks above would fail on a file that breaks them (a lazy import counts too)."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    import zenoh\n    from cloud_audit.store import AuditStore\n", encoding="utf-8")
    assert {top(m) for m in imported_modules(bad)} == {"zenoh", "cloud_audit"}

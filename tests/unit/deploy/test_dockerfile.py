"""The Dockerfile, read statically (no engine here): base, user, lock-first layers, every package and script."""

from __future__ import annotations

import fnmatch
import re
import tomllib
from pathlib import Path

from . import composecheck

ROOT = composecheck.ROOT
TEXT = (ROOT / "Dockerfile").read_text(encoding="utf-8")


def instructions(text: str = TEXT) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with line continuations joined and comments dropped."""
    joined = re.sub(r"\\\n", " ", "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#")))
    return [(m.group(1).upper(), m.group(2).strip()) for m in re.finditer(r"^\s*(\w+)\s+(.*)$", joined, re.M)]


def projects() -> dict[str, Path]:
    """Distribution name -> folder of every pyproject in the repository (what `make install` installs)."""
    found = {}
    paths = [ROOT / "pyproject.toml", ROOT / "proto/pyproject.toml", *sorted(ROOT.glob("services/*/pyproject.toml"))]
    for path in paths:
        found[tomllib.loads(path.read_text())["project"]["name"]] = path.parent
    return found


def dockerignore_patterns() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    return [line.strip() for line in lines if line.strip() and not line.startswith("#")]


def ignored(rel: str, patterns: list[str]) -> bool:
    """Close enough to Docker's matcher for our patterns: a path is out if it or a parent matches one; the last
    matching pattern decides, and a `!pattern` brings a path back in."""
    parts = rel.strip("/").split("/")
    out = False
    for p in patterns:
        negated, pattern = p.startswith("!"), p.lstrip("!")
        for i in range(1, len(parts) + 1):
            candidate = "/".join(parts[:i])
            if fnmatch.fnmatch(candidate, pattern) or (
                    pattern.startswith("**/") and fnmatch.fnmatch(parts[i - 1], pattern[3:])):
                out = not negated
                break
    return out


def test_slim_python_3_11_is_the_default_base_and_every_stage_uses_the_base_argument():
    ins = instructions()
    assert ins[0] == ("ARG", "BASE_IMAGE=python:3.11-slim")
    stages = [args for op, args in ins if op == "FROM"]
    assert len(stages) == 2 and all(re.fullmatch(r"\$\{BASE_IMAGE\}( AS \w+)?", s) for s in stages), stages


def test_the_runtime_stage_takes_the_virtualenv_from_the_build_stage_and_runs_as_a_non_root_user():
    ins = instructions()
    runtime = ins[max(i for i, (op, _) in enumerate(ins) if op == "FROM"):]
    assert ("COPY", "--from=build /opt/venv /opt/venv") in runtime
    assert not [args for op, args in runtime if op == "RUN" and "pip" in args]  # no wheelhouse, no pip here
    users = [args for op, args in ins if op == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert re.search(rf"useradd [^\n]*\b{users[-1]}\b", TEXT)


def test_dependencies_come_from_the_lock_before_any_code_is_copied():
    ins = instructions()
    runs = [i for i, (op, args) in enumerate(ins) if op == "RUN" and "pip install" in args]
    dep_install, code_install = runs[0], runs[-1]
    assert "-c constraints.txt" in ins[dep_install][1]
    assert "download.pytorch.org/whl/cpu" in TEXT  # torch is pinned as 2.13.0+cpu, which PyPI does not have
    copies_before = [args for op, args in ins[:dep_install] if op == "COPY"]
    assert "deploy/offline/wheelhouse/ /wheelhouse/" in copies_before  # empty unless deploy/offline filled it
    copies_before.remove("deploy/offline/wheelhouse/ /wheelhouse/")
    assert all("--find-links /wheelhouse" in ins[i][1] for i in runs)
    assert all(re.fullmatch(r"\S*(constraints\.txt|pyproject\.toml)(\s+\S*(pyproject\.toml))*\s+\S+", c)
               for c in copies_before), copies_before
    assert "--no-deps" in ins[code_install][1] and dep_install < code_install


def test_every_project_is_installed_in_both_steps():
    ins = instructions()
    pip = [args for op, args in ins if op == "RUN" and "pip install" in args]
    for name, folder in projects().items():
        rel = "." if folder == ROOT else f"./{folder.relative_to(ROOT).as_posix()}"
        for step in pip:
            assert re.search(rf"(?<!\S){re.escape(rel)}(?!\S)", step), (name, step)
        pyproject = "pyproject.toml" if folder == ROOT else f"{folder.relative_to(ROOT).as_posix()}/pyproject.toml"
        assert any(op == "COPY" and pyproject in args.split() for op, args in ins), pyproject


def test_copied_paths_exist_and_are_not_excluded_by_dockerignore():
    patterns = dockerignore_patterns()
    for op, args in instructions():
        if op != "COPY" or args.startswith("--from"):
            continue
        *sources, _dest = args.split()
        for source in sources:
            assert (ROOT / source).exists(), source
            assert not ignored(source, patterns), source
    for folder in projects().values():
        src = (folder / "src").relative_to(ROOT).as_posix()
        assert not ignored(src, patterns), src
        for file in (folder / "src").rglob("*"):
            rel = file.relative_to(ROOT).as_posix()
            if "__pycache__" not in rel and ".egg-info" not in rel and file.suffix in (".py", ".toml", ".pt"):
                assert not ignored(rel, patterns), rel


def test_the_checker_of_dockerignore_does_exclude_what_it_should():
    patterns = dockerignore_patterns()
    for rel in (".venv/bin/python", "runs/x/results.json", "src/mindcavs.egg-info/PKG-INFO",
                "services/mec-arbiter/src/mec_arbiter/__pycache__/x.pyc", "tests/unit/x.py", ".git/HEAD",
                "deploy/zenoh/router.json5"):
        assert ignored(rel, patterns), rel
    assert not ignored("deploy/offline/wheelhouse/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl", patterns)


def test_every_command_compose_runs_comes_from_a_package_the_image_installs():
    compose = composecheck.load_compose()["services"]
    ours = {name: folder for name, folder in projects().items()}
    pinned = {line.split("==")[0].lower().replace("_", "-")
              for line in (ROOT / "constraints.txt").read_text().splitlines() if "==" in line}
    scripts = composecheck.console_scripts()
    commands = set()
    for svc in compose.values():
        if svc.get("image") != "mindcavs:local":
            continue
        commands.add(svc["command"][0])
        test = (svc.get("healthcheck") or {}).get("test") or []
        if test[:1] == ["CMD"]:
            commands.add(test[1])
    assert commands >= {"cloud-audit", "mec-arbiter", "vehicle-agent", "sim-conductor", "mindcavs"}
    # keys-init's readiness mark and idle wait use the base system's coreutils and sh (Debian's essential set)
    for command in commands - {"test"}:
        dist = scripts[command]
        assert dist in ours or dist.lower().replace("_", "-") in pinned, (command, dist)
        if dist not in ours:  # third-party (rerun-sdk): a dependency of one of our packages
            requires = {re.split(r"[\s\[=<>!~;]", r, maxsplit=1)[0].lower()
                        for folder in ours.values()
                        for r in tomllib.loads((folder / "pyproject.toml").read_text())["project"]["dependencies"]}
            assert dist.lower() in requires, (command, dist)

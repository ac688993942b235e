"""Reads compose.yaml the way compose does (interpolation, YAML merge keys) and checks it against the stack spec.

A helper of the deploy tests (not collected itself; `from . import composecheck` beside it, loaded by path
from other folders). It imports the services' settings models, to know which environment variables are settings.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml
from mindcavs_proto import load_scenario

from mindcavs import stackspec
from mindcavs.commands.settings_doc import load_model  # noqa: F401 - also used by the tests

ROOT = Path(__file__).resolve().parents[3]
COMPOSE = ROOT / "compose.yaml"
BIN = Path(sys.executable).parent
APP_SERVICES_EXTRA = ("viewer", "keys-init")  # built from our image but not part of the stack the launcher starts
KEYS_INIT = "keys-init"

_VAR = re.compile(r"\$(?:(?P<escaped>\$)|\{(?P<braced>[^}]*)\}|(?P<named>[A-Za-z_][A-Za-z0-9_]*))")
_BRACED = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:-|-|:\?|\?|:\+|\+)(?P<arg>.*))?$", re.S)


# ---- reading -------------------------------------------------------------------------------------------------


def variables_used(text: str) -> set[str]:
    """Names of every `${VAR...}` / `$VAR` compose.yaml interpolates (comments excluded)."""
    names = set()
    for line in text.splitlines():
        code = line.split(" #", 1)[0] if not line.lstrip().startswith("#") else ""
        for m in _VAR.finditer(code):
            if m.group("braced") is not None:
                names.add(_BRACED.match(m.group("braced")).group("name"))
            elif m.group("named"):
                names.add(m.group("named"))
    return names


def interpolate(value: str, env: Mapping[str, str]) -> str:
    """compose's variable substitution: $$, $VAR, ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?err} ..."""

    def one(m: re.Match[str]) -> str:
        if m.group("escaped"):
            return "$"
        if m.group("named"):
            return env.get(m.group("named"), "")
        b = _BRACED.match(m.group("braced"))
        if b is None:
            raise ValueError(f"bad substitution ${{{m.group('braced')}}}")
        name, op, arg = b.group("name", "op", "arg")
        val = env.get(name)
        if op is None:
            return val or ""
        if op == ":-":
            return val if val else arg
        if op == "-":
            return arg if val is None else val
        if op in (":?", "?"):
            if (op == ":?" and not val) or val is None:
                raise ValueError(f"required variable {name}: {arg}")
            return val
        if op == ":+":
            return arg if val else ""
        if op == "+":
            return arg if val is not None else ""
        raise ValueError(f"bad substitution ${{{m.group('braced')}}}")

    return _VAR.sub(one, value)


def _walk(node: Any, env: Mapping[str, str]) -> Any:
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, list):
        return [_walk(n, env) for n in node]
    if isinstance(node, dict):
        return {k: _walk(v, env) for k, v in node.items()}
    return node


def _normalize(service: dict[str, Any]) -> dict[str, Any]:
    s = dict(service)
    env = s.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    s["environment"] = {k: "" if v is None else str(v).lower() if isinstance(v, bool) else str(v)
                        for k, v in env.items()}
    deps = s.get("depends_on") or {}
    if isinstance(deps, list):
        deps = {d: {"condition": "service_started"} for d in deps}
    s["depends_on"] = deps
    if isinstance(s.get("command"), str):
        s["command"] = s["command"].split()
    return s


def parse_compose(text: str, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """compose.yaml as compose sees it: merge keys resolved, variables substituted, services normalized."""
    data = _walk(yaml.safe_load(text), dict(env or {}))
    data = {k: v for k, v in data.items() if not k.startswith("x-")}
    data["services"] = {name: _normalize(s) for name, s in data["services"].items()}
    return data


def load_compose(env: Mapping[str, str] | None = None, path: Path = COMPOSE) -> dict[str, Any]:
    return parse_compose(path.read_text(encoding="utf-8"), env)


def docker_compose() -> str | None:
    return shutil.which("docker-compose")


def docker_compose_config(*files: Path, env: Mapping[str, str] | None = None,
                          cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    """`docker-compose -f FILE... config` (validates without a Docker engine)."""
    binary = docker_compose()
    assert binary, "docker-compose is not installed"
    base = {k: v for k, v in os.environ.items()
            if k in ("PATH", "HOME", "LANG", "LC_ALL") or k.startswith("DOCKER_")}
    with tempfile.NamedTemporaryFile("w", suffix=".env") as empty:  # a developer's .env must not change the result
        argv = [binary, "--env-file", empty.name]
        for f in files:
            argv += ["-f", str(f)]
        return subprocess.run([*argv, "config"], capture_output=True, text=True, cwd=cwd,
                              env={**base, **(env or {})}, timeout=60)


# ---- the stack spec --------------------------------------------------------------------------------------------


def expected_stack(env: Mapping[str, str] | None = None) -> stackspec.Stack:
    """The stack compose should run for these compose variables, as stackspec describes it."""
    values = {v.name: v.default for v in stackspec.COMPOSE_VARIABLES}
    values.update({k: v for k, v in (env or {}).items() if v})
    experiment = stackspec.Experiment(values["SCENARIO"], load_scenario(values["SCENARIO"]), values["MODE"],
                                      int(values["RUNS"]), int(values["SEED"]))
    site = dataclasses.replace(stackspec.COMPOSE_SITE, api_tokens=values["API_TOKENS"])
    return stackspec.build_stack([experiment], site, resume=values["RESUME"] == "true")


def setting_names(model_path: str) -> set[str]:
    model = load_model(model_path)
    prefix = model.model_config.get("env_prefix", "")
    return {f"{prefix}{name.upper()}" for name in model.model_fields}


def console_scripts() -> dict[str, str]:
    """Installed console scripts -> distribution name."""
    scripts = {}
    for dist in metadata.distributions():
        for ep in dist.entry_points:
            if ep.group == "console_scripts":
                scripts[ep.name] = dist.metadata["Name"]
    return scripts


def generated_key_set(command: list[str], folder: Path) -> Path:
    """What keys-init's command writes, written into `folder` instead of its volume (without --owner: no root)."""
    from typer.testing import CliRunner

    from mindcavs.cli import app

    args = list(command[1:])
    if command[:1] != ["mindcavs"] or args[:3] != ["keys", "init", stackspec.COMPOSE_KEYS_DIR]:
        raise ValueError(f"keys-init command {command!r} is not `mindcavs keys init {stackspec.COMPOSE_KEYS_DIR} ...`")
    args[2] = str(folder)
    while "--owner" in args:
        i = args.index("--owner")
        del args[i:i + 2]
    result = CliRunner().invoke(app, args)
    if result.exit_code != 0:
        raise ValueError(f"keys-init command {command!r} failed: {result.output.strip()}")
    return folder


def _in_key_set(value: str, key_set: Path | None) -> str:
    """A path inside compose's key volume, as the same file of a locally generated key set."""
    prefix = stackspec.COMPOSE_KEYS_DIR + "/"
    return str(key_set / value[len(prefix):]) if key_set is not None and value.startswith(prefix) else value


def _model_problems(name: str, model_path: str, env: Mapping[str, str], key_set: Path | None = None) -> list[str]:
    """Values that the settings model would reject (validated the way the service reads them).

    Files in the key volume are read from `key_set`, what keys-init writes there, generated locally.
    """
    from pydantic import ValidationError

    model = load_model(model_path)
    prefix = model.model_config.get("env_prefix", "")
    kwargs = {k[len(prefix):].lower(): _in_key_set(v, key_set) for k, v in env.items() if k.startswith(prefix)}
    try:
        model(**kwargs)
    except ValidationError as exc:
        return [f"{name}: {prefix}{'.'.join(map(str, e['loc'])).upper()}: {e['msg']}" for e in exc.errors()]
    return []


def check_compose(model: dict[str, Any], *, env: Mapping[str, str] | None = None, root: Path = ROOT) -> list[str]:
    """Every way compose.yaml disagrees with the stack spec, the settings models or the repository; [] if none."""
    problems: list[str] = []
    services: dict[str, Any] = model.get("services", {})
    stack = expected_stack(env)
    expected = stack.by_compose_name()
    app_names = set(expected) - {"zenoh"} | set(APP_SERVICES_EXTRA)
    wanted = set(expected) | set(stackspec.COMPOSE_INFRA)
    if set(services) != wanted:
        problems.append(f"services {sorted(services)} != stack + infra {sorted(wanted)}")
    scripts = console_scripts()
    declared_volumes = set((model.get("volumes") or {}).keys())
    key_set_dir = tempfile.TemporaryDirectory()
    key_set: Path | None = None
    keys_command = (services.get(KEYS_INIT) or {}).get("command") or []
    want_keys_command = [interpolate(a, env or {}) for a in stackspec.keys_init_command()]
    if keys_command != want_keys_command:
        problems.append(f"service {KEYS_INIT}: command {keys_command!r} != stackspec.keys_init_command() "
                        f"{want_keys_command!r}")
    try:
        key_set = generated_key_set(keys_command, Path(key_set_dir.name) / "keys")
    except ValueError as exc:
        problems.append(f"service {KEYS_INIT}: {exc}")

    for name, svc in services.items():
        where = f"service {name}"
        # Image and build context.
        if name in app_names:
            build = svc.get("build") or {}
            context = root / (build.get("context", ".") if isinstance(build, dict) else build)
            if not context.is_dir():
                problems.append(f"{where}: build context {context} does not exist")
            dockerfile = context / (build.get("dockerfile", "Dockerfile") if isinstance(build, dict) else "Dockerfile")
            if not dockerfile.is_file():
                problems.append(f"{where}: Dockerfile {dockerfile} does not exist")
            if svc.get("image") != stackspec.APP_IMAGE:
                problems.append(f"{where}: image {svc.get('image')!r} != {stackspec.APP_IMAGE!r}")
            command = svc.get("command") or []
            if not command or command[0] not in scripts or not (BIN / command[0]).exists():
                problems.append(f"{where}: command {command!r} is not an installed console script")
        # Mounts.
        for volume in svc.get("volumes") or []:
            source = volume.split(":", 1)[0] if isinstance(volume, str) else volume.get("source", "")
            if source.startswith((".", "/")):
                if source in stackspec.COMPOSE_OUTPUT_DIRS:
                    continue
                if not (root / source).exists():
                    problems.append(f"{where}: mounted path {source} does not exist")
            elif source not in declared_volumes:
                problems.append(f"{where}: named volume {source!r} is not declared under volumes:")
        # depends_on targets exist and have a healthcheck when waited on as healthy.
        for dep, cond in svc["depends_on"].items():
            if dep not in services:
                problems.append(f"{where}: depends on unknown service {dep!r}")
            elif (cond or {}).get("condition") == "service_healthy" and not services[dep].get("healthcheck"):
                problems.append(f"{where}: waits for {dep} to be healthy, but {dep} has no healthcheck")
        # Environment of infrastructure and extra services: only their images' own variables.
        if name not in expected or name == "zenoh":
            allowed = stackspec.COMPOSE_IMAGE_ENV.get(name, frozenset())
            for key in set(svc["environment"]) - allowed:
                problems.append(f"{where}: environment variable {key} is not a documented compose-only variable")
            continue
        spec = expected[name]
        # Command, environment, readiness, restart and start order against the stack spec.
        if svc.get("command") != [spec.script]:
            problems.append(f"{where}: command {svc.get('command')!r} != stack spec [{spec.script!r}]")
        known = setting_names(spec.type.settings_model)
        for key in sorted(svc["environment"]):
            if key not in known:
                problems.append(f"{where}: environment variable {key} is not a setting of "
                                f"{spec.type.settings_model} (env prefix {spec.type.env_prefix})")
        problems += _model_problems(name, spec.type.settings_model, svc["environment"], key_set)
        if spec.login and f"{stackspec.COMPOSE_KEYS_VOLUME}:{stackspec.COMPOSE_KEYS_DIR}:ro" not in (
                svc.get("volumes") or []):
            problems.append(f"{where}: does not mount the key volume "
                            f"{stackspec.COMPOSE_KEYS_VOLUME}:{stackspec.COMPOSE_KEYS_DIR}:ro")
        if svc["environment"] != dict(spec.env):
            diff = {k: (svc["environment"].get(k), spec.env.get(k))
                    for k in set(svc["environment"]) | set(spec.env) if svc["environment"].get(k) != spec.env.get(k)}
            problems.append(f"{where}: environment differs from the stack spec (compose, spec): {diff}")
        health = ((svc.get("healthcheck") or {}).get("test")) or []
        want_health = spec.health_argv(stackspec.COMPOSE_ENDPOINT, stack.region, stackspec.COMPOSE_SITE.tls_root_ca)
        if want_health and health != ["CMD", *want_health]:
            problems.append(f"{where}: healthcheck {health!r} != ['CMD', *{want_health!r}]")
        if not want_health and health:
            problems.append(f"{where}: has a healthcheck but the stack spec declares no readiness for it")
        if spec.type.service == "vehicle-agent":
            rendered = _normalize(stackspec.compose_agent(spec))
            for key, value in rendered.items():
                if svc.get(key) != value:
                    problems.append(f"{where}: {key} differs from stackspec.compose_agent (compose-override "
                                    f"renders further agents with it): {svc.get(key)!r} != {value!r}")
        if svc.get("healthcheck") and {k: v for k, v in svc["healthcheck"].items() if k != "test"} != (
                stackspec.HEALTHCHECK_TIMING):
            problems.append(f"{where}: healthcheck timing != stackspec.HEALTHCHECK_TIMING")
        if str(svc.get("restart", "no")) != spec.compose_restart:
            problems.append(f"{where}: restart {svc.get('restart')!r} != {spec.compose_restart!r}")
        compose_names = {s.name: s.compose_name for s in stack.services}
        needs = {compose_names[n] for n in spec.needs} | set(stackspec.COMPOSE_EXTRA_NEEDS.get(name, ()))
        if set(svc["depends_on"]) != needs:
            problems.append(f"{where}: depends_on {sorted(svc['depends_on'])} != stack spec {sorted(needs)}")
        for dep, cond in svc["depends_on"].items():
            if (cond or {}).get("condition") != "service_healthy":
                problems.append(f"{where}: depends_on {dep} must wait for service_healthy")

    problems += _check_router(services.get("zenoh"), root, key_set, services.get(KEYS_INIT))
    problems += _check_api_port(services.get("cloud-audit"))
    key_set_dir.cleanup()
    return problems


def _check_router(svc: dict[str, Any] | None, root: Path, key_set: Path | None,
                  keys_init: dict[str, Any] | None) -> list[str]:
    """The router runs the installed zenoh's image on the config keys-init writes into the key volume."""
    if svc is None:
        return ["no zenoh service"]
    problems = []
    want = f"eclipse/zenoh:{metadata.version('eclipse-zenoh')}"
    if svc.get("image") != want:
        problems.append(f"service zenoh: image {svc.get('image')!r} != {want!r} (the installed eclipse-zenoh)")
    command = svc.get("command") or []
    if command[:1] != ["-c"] or len(command) < 2:
        problems.append(f"service zenoh: command {command!r} does not pass a config file with -c")
        return problems
    if command[1] != stackspec.ROUTER_CONFIG:
        problems.append(f"service zenoh: config {command[1]} is not the one keys-init writes "
                        f"({stackspec.ROUTER_CONFIG})")
        return problems
    if f"{stackspec.COMPOSE_KEYS_VOLUME}:{stackspec.COMPOSE_KEYS_DIR}:ro" not in (svc.get("volumes") or []):
        problems.append(f"service zenoh: does not mount the key volume at {stackspec.COMPOSE_KEYS_DIR}")
    if keys_init is None or f"{stackspec.COMPOSE_KEYS_VOLUME}:{stackspec.COMPOSE_KEYS_DIR}" not in (
            keys_init.get("volumes") or []):
        problems.append(f"service {KEYS_INIT}: missing, or does not write the key volume")
    if (svc["depends_on"].get(KEYS_INIT) or {}).get("condition") != "service_healthy":
        problems.append(f"service zenoh: must wait for {KEYS_INIT} with service_healthy (its key set complete)")
    if keys_init is not None:
        problems += _check_keys_init_stays_up(keys_init)
    if key_set is None:
        return problems
    return problems + check_router_config(key_set / stackspec.ROUTER_CONFIG.rsplit("/", 1)[1])


def _check_keys_init_stays_up(keys_init: dict[str, Any]) -> list[str]:
    """keys-init runs its command, marks the key set ready and stays up; healthy on the mark.

    A container that exits stops the whole stack under compose v1's `up --exit-code-from`, so it must not exit.
    """
    problems = []
    entrypoint = keys_init.get("entrypoint") or []
    if (entrypoint[:2] != ["sh", "-c"] or len(entrypoint) < 3 or not entrypoint[2].startswith('"$@" && ')
            or f"touch {stackspec.KEYS_READY_FILE}" not in entrypoint[2] or "exec sleep infinity" not in entrypoint[2]):
        problems.append(f"service {KEYS_INIT}: entrypoint {entrypoint!r} must run its command, touch "
                        f"{stackspec.KEYS_READY_FILE} and stay up (sleep infinity)")
    test = (keys_init.get("healthcheck") or {}).get("test")
    if test != ["CMD", "test", "-f", stackspec.KEYS_READY_FILE]:
        problems.append(f"service {KEYS_INIT}: healthcheck {test!r} must test -f {stackspec.KEYS_READY_FILE}")
    return problems


def check_router_config(path: Path) -> list[str]:
    """A router config as compose's router needs it: valid for zenoh 1.10, router mode, no multicast, its port,
    users and default-deny access control, and the REST plugin its healthcheck asks."""
    import zenoh

    source = path.name
    problems = []
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as exc:  # ZError: the same parser and schema as zenohd 1.10
        return [f"service zenoh: {source} is not a valid Zenoh config: {exc}"]
    if json.loads(conf.get_json("mode")) != "router":
        problems.append(f"service zenoh: {source} mode is not router")
    if json.loads(conf.get_json("scouting/multicast/enabled")) is not False:
        problems.append(f"service zenoh: {source} must switch multicast scouting off")
    port = stackspec.COMPOSE_ENDPOINT.rsplit(":", 1)[1]
    if not any(e.endswith(f":{port}") for e in json.loads(conf.get_json("listen/endpoints"))):
        problems.append(f"service zenoh: {source} does not listen on port {port}")
    if json.loads(conf.get_json("access_control/default_permission")) != "deny" or not json.loads(
            conf.get_json("access_control/enabled")):
        problems.append(f"service zenoh: {source} must enable access control with default deny")
    if not json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")):
        problems.append(f"service zenoh: {source} has no usrpwd users file")
    try:
        rest = json.loads(conf.get_json("plugins/rest/http_port"))
    except Exception:  # ZError: no such key
        rest = None
    if rest != stackspec.ROUTER_REST:
        problems.append(f"service zenoh: {source} has no REST plugin on {stackspec.ROUTER_REST} (its healthcheck)")
    return problems


def _check_api_port(svc: dict[str, Any] | None) -> list[str]:
    if svc is None:
        return []
    port = svc["environment"].get("AUDIT_API_PORT")
    targets = [str(p).rsplit(":", 1)[-1] if not isinstance(p, dict) else str(p.get("target"))
               for p in svc.get("ports") or []]
    if port not in targets:
        return [f"service cloud-audit: AUDIT_API_PORT {port} is not published (ports {targets})"]
    return []

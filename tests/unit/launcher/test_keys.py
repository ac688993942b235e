"""`mindcavs keys init` and the launcher's key sets: every participant gets a working identity."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mindcavs_proto import load_scenario
from mindcavs_proto.security import Role, load_bundle, load_identity
from typer.testing import CliRunner

from mindcavs import launcher
from mindcavs.cli import app


def test_keys_init_issues_every_participant_of_the_scenarios(tmp_path: Path) -> None:
    folder = tmp_path / "keys"
    result = CliRunner().invoke(app, ["keys", "init", str(folder), "--scenario", "S2", "--mec", "mec-1",
                                      "--mec", "mec-2", "--vehicles", "V9:emergency"])
    assert result.exit_code == 0, result.output
    bundle = load_bundle(folder / "trust.json")
    roles = {c.subject: c.role for c in bundle.certificates}
    vehicles = {v.vehicle_id for v in load_scenario("S2").vehicles if v.connected}
    assert roles == {**dict.fromkeys(vehicles | {"V9"}, Role.VEHICLE), "mec-1": Role.MEC, "mec-2": Role.MEC,
                     "sim-conductor": Role.CONDUCTOR, "cloud-audit": Role.CLOUD_AUDIT,
                     "rerun-bridge": Role.RERUN_BRIDGE}
    emergency = {c.subject for c in bundle.certificates if "emergency" in c.permissions}
    assert emergency == {"V9"}
    assert (folder / "participants" / "mec-2.key.pem").stat().st_mode & 0o777 == 0o600
    again = CliRunner().invoke(app, ["keys", "init", str(folder)])
    assert again.exit_code == 2 and "--force" in again.output
    assert CliRunner().invoke(app, ["keys", "init", str(folder), "--force", "--vehicles", "V1"]).exit_code == 0
    assert load_bundle(folder / "trust.json").root.digest != bundle.root.digest  # rotated


def _experiment(name: str = "S2") -> launcher.Experiment:
    return launcher.Experiment(name, load_scenario(name), "mind", 1, 0)


def test_a_launch_gets_a_fresh_key_set_and_every_service_its_identity(tmp_path: Path) -> None:
    first = launcher.plan_launch([_experiment()], tmp_path, router_port=17011, api_port=18011)
    second = launcher.plan_launch([_experiment()], tmp_path, router_port=17012, api_port=18012)
    bundles = set()
    for plan in (first, second):
        for spec in (*plan.services[1:], *plan.conductors):
            prefix = next(k[: -len("KEY_FILE")] for k in spec.env if k.endswith("KEY_FILE"))
            identity = load_identity(spec.env[f"{prefix}KEY_FILE"], spec.env[f"{prefix}CERT_FILE"],
                                     spec.env[f"{prefix}TRUST_BUNDLE"])
            assert identity.signer is not None and identity.verifier is not None
            bundles.add(spec.env[f"{prefix}TRUST_BUNDLE"])
    assert len(bundles) == 2  # one key set per launch
    audit = next(s for s in second.services if s.name == "cloud-audit")
    roots = audit.env["AUDIT_TRUSTED_ROOTS"].split(",")
    assert len(roots) == 1 and json.loads(Path(roots[0]).read_text())["role"] == "root"  # the first launch's


def test_given_keys_must_cover_every_participant(tmp_path: Path) -> None:
    folder = tmp_path / "keys"
    CliRunner().invoke(app, ["keys", "init", str(folder), "--vehicles", "V1"])
    with pytest.raises(launcher.LaunchError, match="no key or certificate for V2"):
        launcher.plan_launch([_experiment()], tmp_path, keys=folder)


def test_security_off_sets_no_identity(tmp_path: Path) -> None:
    plan = launcher.plan_launch([_experiment()], tmp_path, security=False)
    assert not any(k.endswith("KEY_FILE") for s in plan.services for k in s.env)
    assert not (tmp_path / "keys").exists()


def test_reuse_keeps_a_tls_key_set_but_refuses_one_made_without_tls(tmp_path: Path) -> None:
    tls = ["--tls-host", "zenoh", "--router-listen", "tls/0.0.0.0:7447"]
    with_tls, without = tmp_path / "tls", tmp_path / "tcp"
    assert CliRunner().invoke(app, ["keys", "init", str(with_tls), "--vehicles", "V1", "--reuse", *tls]).exit_code == 0
    kept = CliRunner().invoke(app, ["keys", "init", str(with_tls), "--vehicles", "V1", "--reuse", *tls])
    assert kept.exit_code == 0 and "kept" in kept.output
    assert CliRunner().invoke(app, ["keys", "init", str(without), "--vehicles", "V1"]).exit_code == 0
    # compose's keys-init on a volume from before TLS: the router config there would listen on tcp/ only
    refused = CliRunner().invoke(app, ["keys", "init", str(without), "--vehicles", "V1", "--reuse", *tls])
    assert refused.exit_code == 2 and "tls/ca.pem" in refused.output and "--force" in refused.output


def test_keys_init_of_a_regions_scenario_issues_one_mec_per_region_and_region_router_configs_on_request(tmp_path):
    split = tmp_path / "split.toml"
    made = CliRunner().invoke(app, ["scenario", "generate", "--vehicles", "6", "--seed", "1", "--regions", "3",
                                    "--out", str(split)])
    assert made.exit_code == 0, made.output
    folder = tmp_path / "keys"
    result = CliRunner().invoke(app, ["keys", "init", str(folder), "--scenario", str(split)])
    assert result.exit_code == 0, result.output
    mecs = {c.subject for c in load_bundle(folder / "trust.json").certificates if c.role is Role.MEC}
    assert mecs == {"mec-r1", "mec-r2", "mec-r3"}
    assert not list(folder.glob("zenoh-router-r*.json5"))
    experiment = launcher.Experiment(str(split), load_scenario(split), "mind", 1, 0)
    with pytest.raises(launcher.LaunchError, match="--region-routers"):
        launcher.plan_launch([experiment], tmp_path / "out", keys=folder, region_routers=True)
    again = CliRunner().invoke(app, ["keys", "init", str(folder), "--scenario", str(split), "--region-routers",
                                     "--force"])
    assert again.exit_code == 0, again.output
    assert sorted(p.name for p in folder.glob("zenoh-router-r*.json5")) == ["zenoh-router-r2.json5",
                                                                            "zenoh-router-r3.json5"]
    plan = launcher.plan_launch([experiment], tmp_path / "out", keys=folder, region_routers=True)
    assert {"router-r2", "router-r3"} <= {s.name for s in plan.services}
    # --reuse keeps a set only when it has everything asked for: regional MECs, region routers, their TLS files
    kept = CliRunner().invoke(app, ["keys", "init", str(folder), "--scenario", str(split), "--region-routers",
                                    "--reuse"])
    assert kept.exit_code == 0 and "kept" in kept.output, kept.output
    (folder / "zenoh-router-r3.json5").unlink()
    lacking = CliRunner().invoke(app, ["keys", "init", str(folder), "--scenario", str(split), "--region-routers",
                                       "--reuse"])
    assert lacking.exit_code == 2 and "zenoh-router-r3.json5" in lacking.output, lacking.output
    single = CliRunner().invoke(app, ["keys", "init", str(folder), "--reuse"])  # the built-in scenarios: mec-1
    assert single.exit_code == 2 and "mec-1" in single.output, single.output
    tls = tmp_path / "tls-keys"
    made_tls = CliRunner().invoke(app, ["keys", "init", str(tls), "--scenario", str(split), "--region-routers",
                                        "--tls-host", "zenoh", "--router-listen", "tls/0.0.0.0:7447"])
    assert made_tls.exit_code == 0, made_tls.output
    (tls / "tls" / "router-r2.key").unlink()
    lacking_tls = CliRunner().invoke(app, ["keys", "init", str(tls), "--scenario", str(split), "--region-routers",
                                           "--tls-host", "zenoh", "--reuse"])
    assert lacking_tls.exit_code == 2 and "tls/router-r2.key" in lacking_tls.output, lacking_tls.output
    # scenarios of different regions cannot share one key set's MECs
    mixed = CliRunner().invoke(app, ["keys", "init", str(tmp_path / "k2"), "--scenario", "S1", "--scenario",
                                     str(split)])
    assert mixed.exit_code == 2 and "same MEC regions" in mixed.output


def test_a_vehicle_named_by_a_scenario_and_by_vehicles_keeps_the_emergency_grant_either_gives():
    from mindcavs.keyset import participants

    (v1, v2) = [p for p in participants([("V1", True), ("V2", False), ("V1", False), ("V2", True)])
                if p.role is Role.VEHICLE]
    assert (v1.subject, v2.subject) == ("V1", "V2")
    assert v1.permissions == v2.permissions and v1.permissions  # both keep the emergency class

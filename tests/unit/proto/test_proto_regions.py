"""MEC regions on the wire: the scenario's [regions], who may use which region's keys, and what a launch starts."""

from __future__ import annotations

import math

import pytest
from mindcavs_proto import (
    Keys,
    RegionsSpec,
    common_regions,
    handover_all_regions,
    load_scenario,
    region_mec_id,
    region_of,
)
from mindcavs_proto.security import Role
from mindcavs_proto.zenoh_access import PUT, QUERY, QUERYABLE, SUBSCRIBE, grants
from pydantic import ValidationError

REGIONS = RegionsSpec(names=("west", "east"), boundaries_m=(500.0,), overlap_m=100.0)


def test_a_position_belongs_to_exactly_one_region_and_plans_reach_a_neighbour_within_the_overlap():
    assert [REGIONS.name_at(x) for x in (-5.0, 499.99, 500.0, 1e9)] == ["west", "west", "east", "east"]
    assert REGIONS.extent_m(0) == (-math.inf, 500.0) and REGIONS.extent_m(1) == (500.0, math.inf)
    assert REGIONS.neighbours(0) == (1,) and REGIONS.neighbours(1) == (0,)
    assert REGIONS.reaches(1, 300.0, 400.0)  # ends exactly at the overlap's edge
    assert not REGIONS.reaches(1, 300.0, 399.9)
    assert REGIONS.reaches(0, 599.9, 700.0) and not REGIONS.reaches(0, 600.0, 700.0)


@pytest.mark.parametrize("bad", [
    {"names": ("a",), "boundaries_m": ()},
    {"names": ("a", "a"), "boundaries_m": (1.0,)},
    {"names": ("a", "b/c"), "boundaries_m": (1.0,)},
    {"names": ("a", "b"), "boundaries_m": ()},
    {"names": ("a", "b", "c"), "boundaries_m": (5.0, 5.0)},
    {"names": ("a", "b"), "boundaries_m": (5.0,), "overlap_m": -1.0},
])
def test_a_bad_regions_table_is_refused(bad):
    with pytest.raises(ValidationError):
        RegionsSpec(**bad)


def test_a_scenario_without_regions_keeps_its_bytes_and_scenarios_launched_together_must_agree():
    s1 = load_scenario("S1")
    assert "regions" not in s1.model_dump_json()
    split = s1.model_copy(update={"regions": REGIONS})
    assert common_regions([s1, load_scenario("S2")]) == ()
    assert common_regions([split, split]) == ("west", "east")
    with pytest.raises(ValueError, match="same MEC regions"):
        common_regions([s1, split])


def test_each_region_s_arbiter_serves_only_its_own_keys_and_a_vehicle_asks_any_region_only_for_itself():
    regions = REGIONS.names
    west, east = Keys("west"), Keys("east")
    vehicle = grants("V1", Role.VEHICLE, Keys("local"), regions)
    assert set(vehicle.send[QUERY]) == {west.arbiter_request("V1"), east.arbiter_request("V1")}
    mec = grants(region_mec_id("west"), Role.MEC, Keys("local"), regions)
    assert west.arbiter_request_all() in mec.send[QUERYABLE] and east.arbiter_request_all() not in mec.send[QUERYABLE]
    assert west.arbiter_handover() in mec.send[PUT] and east.arbiter_handover() not in mec.send[PUT]
    assert handover_all_regions() in mec.send[SUBSCRIBE] and west.arbiter_batch_decided() in mec.send[PUT]
    conductor = grants("sim-conductor", Role.CONDUCTOR, Keys("local"), regions)
    assert {west.arbiter_batch_decided(), east.arbiter_batch_decided()} <= set(conductor.send[SUBSCRIBE])
    assert set(conductor.send[QUERY]) == {west.arbiter_status(), east.arbiter_status()}
    assert region_of(east.arbiter_handover()) == "east"
    # one region: the road's own keys, exactly as before regions existed
    assert grants("V1", Role.VEHICLE, Keys("local")).send[QUERY] == (Keys("local").arbiter_request("V1"),)


def test_a_region_router_gets_its_arbiter_s_rights_on_the_road_router_and_a_config_that_logs_in_there(tmp_path):
    import json

    from mindcavs_proto.zenoh_access import REGION_ROUTER_ROLE, ZENOH_ROUTER_CONFIG, issue_zenoh_access

    regions = ("west", "east")
    linked = grants("router-east", REGION_ROUTER_ROLE, Keys("local"), regions)
    assert linked == grants(region_mec_id("east"), Role.MEC, Keys("local"), regions)
    with pytest.raises(ValueError, match="serves none"):
        grants("router-north", REGION_ROUTER_ROLE, Keys("local"), regions)
    issue_zenoh_access(tmp_path, [("mec-west", Role.MEC), ("mec-east", Role.MEC)], mec_regions=regions,
                       region_routers=True)
    road = json.loads((tmp_path / ZENOH_ROUTER_CONFIG).read_text().split("\n", 1)[1])
    assert "router-east" in {s["id"] for s in road["access_control"]["subjects"]}
    assert not (tmp_path / "zenoh-router-west.json5").exists()  # the first region stays on the road's router
    east = json.loads((tmp_path / "zenoh-router-east.json5").read_text().split("\n", 1)[1])
    login = east["transport"]["auth"]["usrpwd"]
    assert login["user"] == "router-east" and login["password"] and "access_control" not in east
    assert f"router-east:{login['password']}" in (tmp_path / "zenoh-users.txt").read_text()


def test_a_tls_key_set_gives_each_region_router_its_own_certificate_and_the_ca_to_check_the_road_router_with(tmp_path):
    import json

    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from mindcavs_proto.zenoh_access import issue_zenoh_access, tls_files

    issue_zenoh_access(tmp_path, [("mec-west", Role.MEC), ("mec-east", Role.MEC)], mec_regions=("west", "east"),
                       region_routers=True, tls_hostnames=("zenoh",), listen=("tls/0.0.0.0:7447",),
                       rest_http_port="127.0.0.1:8000")
    road, own = tls_files(tmp_path), tls_files(tmp_path, "east")
    ca = x509.load_pem_x509_certificate(road.ca_file.read_bytes())

    def names(path):
        cert = x509.load_pem_x509_certificate(path.read_bytes())
        cert.verify_directly_issued_by(ca)
        return cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(
            x509.DNSName)

    assert names(road.cert_file) == ["zenoh"]
    assert names(own.cert_file) == ["zenoh-east"]  # not the road router's name: it cannot stand in for it
    assert own.key_file.stat().st_mode & 0o077 == 0
    assert not tls_files(tmp_path, "west").cert_file.exists()  # the first region is on the road's router
    east = json.loads((tmp_path / "zenoh-router-east.json5").read_text().split("\n", 1)[1])
    assert east["transport"]["link"]["tls"] == {"listen_certificate": str(own.cert_file.resolve()),
                                                "listen_private_key": str(own.key_file.resolve()),
                                                "root_ca_certificate": str(road.ca_file.resolve())}
    assert east["listen"]["endpoints"] == ["tls/0.0.0.0:7447"] and east["plugins"]["rest"]["http_port"]
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key(own.key_file.read_bytes(), None)
    assert isinstance(key, ec.EllipticCurvePrivateKey)
    assert key.public_key().public_numbers() == x509.load_pem_x509_certificate(
        own.cert_file.read_bytes()).public_key().public_numbers()

"""Boundary plans count only when the MEC of the region their key names signed them (a real router, no ACL)."""

from __future__ import annotations

import time

from mindcavs_proto import BoundaryPlans, Keys, bus, handover_all_regions, handover_signer
from mindcavs_proto.bus import open_session
from mindcavs_proto.security import BUNDLE, Participant, Role, identity_files, issue_deployment, load_identity


def _identity(folder, subject):
    files = identity_files(folder, subject)
    return load_identity(str(files.key_file), str(files.cert_file), str(folder / BUNDLE))


def test_a_mec_cannot_hand_over_for_another_region_even_on_an_open_router(tmp_path, zenoh_settings):
    issue_deployment(tmp_path, [Participant(m, Role.MEC) for m in ("mec-r1", "mec-r2", "mec-r3")])
    receiver = _identity(tmp_path, "mec-r1")
    got: list[tuple[str, str]] = []
    with open_session(zenoh_settings) as listening, open_session(zenoh_settings) as speaking:
        sub = bus.subscribe(listening, handover_all_regions(), BoundaryPlans,
                            lambda plans, key: got.append((plans.mec_id, key)), identity=receiver, kind="handover",
                            subject_of_key=handover_signer)
        time.sleep(0.5)
        r2_key = Keys("r2").arbiter_handover()
        for signer in ("mec-r3", "mec-r2"):  # r3's MEC speaking for r2 first, then r2's own
            plans = BoundaryPlans(run_id="run", mec_id="mec-r2", region="r2", step=4)
            bus.publish(speaking, r2_key, plans, identity=_identity(tmp_path, signer), kind="handover", block=True)
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        sub.undeclare()
    assert got == [("mec-r2", r2_key)]
    assert receiver.verifier.snapshot()["wrong_subject"] == 1
    assert handover_signer("mindcavs/@v1/r2/arbiter/handover") == "mec-r2"
    assert handover_signer("mindcavs/@v1/bad@name/arbiter/handover") == ""  # nobody may sign for it

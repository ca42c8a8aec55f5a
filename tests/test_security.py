"""Security (protocol/security.py): generated access control, mutual TLS and user/password on live processes.

Certificates are made at test time with ``cryptography``: a throwaway CA, one leaf per
identity, and a second CA whose certificates must be refused.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from powerbeam.cli.security import security_group
from powerbeam.launcher import Child
from protocol import keys
from protocol import security as sec
from protocol.codec import decode_frame, decode_status, encode_command
from protocol.conformance import format_results, run_conformance
from protocol.messages import Command
from protocol.session import COMMAND_QOS, TransportConfig
from protocol.status import rig_status
from tests.helpers import descendants, service, wait_exit, wait_listening

# --- a throwaway PKI ---------------------------------------------------------------------


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write(directory: Path, stem: str, key, cert) -> tuple[Path, Path]:
    key_path, cert_path = directory / f"{stem}.key", directory / f"{stem}.pem"
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return cert_path, key_path


class Authority:
    """A certificate authority issuing leaf certificates valid for 127.0.0.1 and localhost."""

    def __init__(self, directory: Path, name: str) -> None:
        self.directory, self.name = directory, name
        directory.mkdir(parents=True, exist_ok=True)
        self.key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.UTC)
        self.cert = (
            x509.CertificateBuilder().subject_name(_name(name)).issuer_name(_name(name))
            .public_key(self.key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(self.key, hashes.SHA256())
        )
        self.ca_path = directory / "ca.pem"
        self.ca_path.write_bytes(self.cert.public_bytes(serialization.Encoding.PEM))

    def issue(self, cn: str) -> tuple[Path, Path]:
        """(certificate, private key) files of a leaf with common name ``cn``."""
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.UTC)
        cert = (
            x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(self.cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(self.key, hashes.SHA256())
        )
        return _write(self.directory, cn, key, cert)

    def tls(self, cn: str) -> dict:
        cert, key = self.issue(cn)
        return sec.tls(self.ca_path, cert, key)


RIG = "sec"
ROLES = {"plant": ["plant"], "controller": ["controller"], "recorder": ["recorder"]}


def tls_endpoint(port: int) -> str:
    return f"tls/127.0.0.1:{port}"


def _tokens(session) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(keys.alive(RIG), timeout=1.0) if r.ok is not None]


def _info_replies(session) -> int:
    return sum(r.ok is not None for r in session.get(keys.info(RIG), timeout=1.0))


def _wait_plant(session, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while keys.alive(RIG, "plant") not in _tokens(session):
        assert time.monotonic() < deadline, "the plant never appeared"
    # A status reply proves the plant registered this session's subscriptions (same link, in order).
    while not any(r.ok is not None for r in session.get(keys.status(RIG, "plant"), timeout=1.0)):
        assert time.monotonic() < deadline, "the plant never answered its status query"


def _sees_nothing(session, seconds: float = 1.0) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if _tokens(session) or _info_replies(session):
            return False
    return True


# --- generated access control (no network) -------------------------------------------


def test_generated_acl_gives_command_to_the_controller_only() -> None:
    acl = sec.access_control(RIG, {"plant": ["p.cn"], "controller": ["c1", "c2"], "observer": ["o"]})["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}

    def who_may(message: str, key: str, flow: str = "ingress") -> set[str]:
        return {p["id"] for p in acl["policies"] for rid in p["rules"] if flow in rules[rid]["flows"]
                and message in rules[rid]["messages"] and key in rules[rid]["key_exprs"]}

    assert who_may("put", keys.command(RIG)) == {"controller"}
    assert who_may("put", f"{keys.prefix(RIG)}/control/**") == {"controller"}
    assert who_may("put", keys.frame(RIG)) == {"plant"}
    assert who_may("reply", keys.info(RIG)) == who_may("declare_queryable", keys.info(RIG)) == {"plant"}
    assert who_may("liveliness_token", keys.alive(RIG, "plant")) == {"plant"}
    assert who_may("query", f"{keys.prefix(RIG)}/status/**") == {"plant", "controller", "observer"}
    assert who_may("put", keys.frame(RIG), "egress") == {"controller"}  # the observer reads through '**'
    view = sec.access_control(RIG, {"plant": ["p"], "view": ["v"]})["access_control"]
    view_rules = {r["id"]: r for r in view["rules"]}

    def view_may(message: str, key: str, flow: str = "ingress") -> set[str]:
        return {p["id"] for p in view["policies"] for rid in p["rules"] if flow in view_rules[rid]["flows"]
                and message in view_rules[rid]["messages"] and key in view_rules[rid]["key_exprs"]}

    latest = keys.latest_frame(RIG)
    assert view_may("query", latest) == view_may("reply", latest, "egress") == {"view"}
    assert view_may("declare_queryable", latest) == view_may("reply", latest) == {"plant"}
    assert view_may("put", keys.frame(RIG), "egress") == {"view"} and view_may("put", keys.command(RIG)) == set()
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["controller"]["cert_common_names"] == ["c1", "c2"]
    by_user = sec.access_control(RIG, {"controller": ["alice"]}, identity="username")["access_control"]
    assert by_user["subjects"] == [{"id": "controller", "usernames": ["alice"]}]
    for bad in ({}, {"pilot": ["x"]}, {"controller": [" "]}):
        with pytest.raises(sec.SecurityConfigError):
            sec.access_control(RIG, bad)


def test_config_files_nest_and_stay_private(tmp_path) -> None:
    path = sec.write_config(tmp_path / "n.json5", sec.access_control(RIG, ROLES), mode="peer",
                            connect=["tls/10.0.0.1:7447"])
    doc = json.loads(path.read_text())
    assert doc["listen"] == {"endpoints": []} and doc["connect"] == {"endpoints": ["tls/10.0.0.1:7447"]}
    assert doc["access_control"]["default_permission"] == "deny" and path.stat().st_mode & 0o077 == 0
    TransportConfig(config_file=str(path)).to_zenoh()  # Zenoh accepts the file
    out = CliRunner().invoke(security_group, ["acl", "--rig", RIG, "--controller-cn", "ctl", "--plant-cn", "pl"])
    assert out.exit_code == 0, out.output
    printed = json.loads(out.output)
    assert {s["id"] for s in printed["access_control"]["subjects"]} == {"plant", "controller"}


# --- access control on a live plant ------------------------------------------------------


def _plant_config(tmp_path: Path, mechanism: str) -> tuple[Path, str, dict]:
    """The plant's config file, its endpoint's protocol, and the client settings per identity."""
    if mechanism == "mtls":
        ca = Authority(tmp_path / "pki", "powerbeam-test-ca")
        plant = sec.write_config(tmp_path / "plant.json5", sec.access_control(RIG, ROLES), ca.tls("plant"))
        return plant, "tls", {who: ca.tls(who) for who in ("controller", "intruder")}
    users = sec.write_password_file(tmp_path / "users.txt", {"controller": "ctl-secret", "intruder": "int-secret"})
    acl = sec.access_control(RIG, ROLES, identity="username")
    plant = sec.write_config(tmp_path / "plant.json5", acl, sec.user_password(dictionary_file=users))
    return plant, "tcp", {"controller": sec.user_password("controller", "ctl-secret"),
                          "intruder": sec.user_password("intruder", "int-secret")}


@pytest.mark.parametrize("mechanism", ["mtls", "usrpwd"])
@pytest.mark.hil
def test_access_control_keeps_an_unauthorized_session_off_the_command_key(tmp_path, free_port, mechanism) -> None:
    config, proto, clients = _plant_config(tmp_path, mechanism)
    endpoint = f"{proto}/127.0.0.1:{free_port}"
    plant = service("plant", tmp_path, "plant", "--rig", RIG, "--zenoh-config", str(config), "--listen", endpoint,
                    "--set", "grid=64")
    sessions = []
    try:
        authorized_transport = sec.secure(TransportConfig(connect=(endpoint,)), clients["controller"])
        authorized = authorized_transport.open()
        intruder = sec.secure(TransportConfig(connect=(endpoint,)), clients["intruder"]).open()
        sessions += [authorized, intruder]
        frames: list[bytes] = []
        intruder_frames: list[bytes] = []
        authorized.declare_subscriber(keys.frame(RIG), lambda s: frames.append(s.payload.to_bytes()))
        intruder.declare_subscriber(keys.frame(RIG), lambda s: intruder_frames.append(s.payload.to_bytes()))
        _wait_plant(authorized)
        ours = authorized.declare_publisher(keys.command(RIG), **COMMAND_QOS)
        theirs = intruder.declare_publisher(keys.command(RIG), **COMMAND_QOS)

        ours.put(encode_command(Command(seq=1, frame_seq=0, control=np.array([0.25, -0.5]))))
        deadline = time.monotonic() + 10
        while not frames:
            assert time.monotonic() < deadline, "the authorized command got no frame"
            time.sleep(0.01)
        # The intruder's commands would be accepted (a new stream) if they reached the plant.
        theirs.put(encode_command(Command(seq=1, frame_seq=0, control=np.array([5.0, 5.0]))))
        theirs.put(encode_command(Command(seq=2, frame_seq=1, control=np.array([5.0, 5.0]))))
        time.sleep(1.0)
        assert len(frames) == 1, "a frame answered the intruder"
        ours.put(encode_command(Command(seq=2, frame_seq=1, control=np.array([0.75, 0.5]))))
        while len(frames) < 2:
            assert time.monotonic() < deadline, "the second authorized command got no frame"
            time.sleep(0.01)
        decoded = [decode_frame(f) for f in frames]
        assert [f.command_seq for f in decoded] == [1, 2]
        assert np.array_equal(decoded[0].control, [0.25, -0.5]) and np.array_equal(decoded[1].control, [0.75, 0.5])
        plant_status = {e["node"]: e for e in rig_status(RIG, authorized_transport, 3.0)}["plant"]["counters"]
        assert plant_status["commands_accepted"] == 2 and plant_status["commands_rejected"] == 0  # never reached it
        # Default deny: the intruder gets no frame, no rig description, and does not even see the plant.
        assert not intruder_frames and _sees_nothing(intruder, 1.0)
        if mechanism == "usrpwd":
            wrong = sec.secure(TransportConfig(connect=(endpoint,)), sec.user_password("controller", "guess")).open()
            sessions.append(wrong)
            assert _sees_nothing(wrong, 1.0)  # a wrong password does not even open a link
    finally:
        for s in sessions:
            s.close()
        plant.stop()
    assert plant.poll() == 0, (tmp_path / "plant.log").read_text()
    assert not descendants()


# --- the loop over mutual TLS ------------------------------------------------------------


@pytest.mark.hil
def test_loop_over_mutual_tls_and_clients_without_a_valid_certificate(tmp_path, free_ports) -> None:
    plant_port, ctrl_port, rec_port = free_ports(3)
    ca = Authority(tmp_path / "pki", "powerbeam-test-ca")
    other = Authority(tmp_path / "other", "someone-else-ca")
    acl = sec.access_control(RIG, ROLES)
    configs = {who: str(sec.write_config(tmp_path / f"{who}.json5", acl, ca.tls(who)))
               for who in ("plant", "controller", "recorder")}
    plant_ep, ctrl_ep, rec_ep = (tls_endpoint(p) for p in (plant_port, ctrl_port, rec_port))
    plant = service("plant", tmp_path, "plant", "--rig", RIG, "--zenoh-config", configs["plant"], "--listen", plant_ep,
                    "--set", "grid=64")
    recorder = service("recorder", tmp_path, "record", "--rig", RIG, "--zenoh-config", configs["recorder"],
                       "--listen", rec_ep, "--connect", plant_ep, "--connect", ctrl_ep, "--expect", "plant",
                       "--expect", "controller", "--out", str(tmp_path / "run.mcap"),
                       "--summary", str(tmp_path / "recording.json"))
    controller = service("controller", tmp_path, "controller", "--rig", RIG, "--zenoh-config", configs["controller"],
                         "--listen", ctrl_ep, "--connect", plant_ep, "--exchanges", "300", "--wait-for", "recorder",
                         "--summary", str(tmp_path / "summary.json"), "--quiet")
    sessions = []
    try:
        assert wait_exit(controller, 120) == 0, (tmp_path / "controller.log").read_text()
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["exchanges"] == 300 and summary["protocol_errors"] == 0
        recorder.stop()
        recording = json.loads((tmp_path / "recording.json").read_text())["channels"]
        assert recording[keys.command(RIG)]["messages"] == 300 and recording[keys.frame(RIG)]["messages"] == 300
        # The conformance suite, with the controller's identity, passes through TLS and access control.
        results = run_conformance(RIG, sec.secure(TransportConfig(connect=(plant_ep,)), ca.tls("controller")),
                                  quiet_s=0.25)
        assert all(r.passed for r in results), format_results(results)
        # Clients the plant must refuse: no certificate at all, and a "controller" certificate of another CA.
        no_cert = {"transport/link/tls": {"root_ca_certificate": str(ca.ca_path), "enable_mtls": True},
                   "transport/link/protocols": ["tls"]}
        for settings in (no_cert, other.tls("controller")):
            s = sec.secure(TransportConfig(connect=(plant_ep,)), settings).open()
            sessions.append(s)
            assert _sees_nothing(s), "a client without a valid certificate saw the plant"
        # A plain-TCP client to the TLS port gets nothing either.
        plain = TransportConfig(connect=(f"tcp/127.0.0.1:{plant_port}",), extra={"listen/endpoints": []}).open()
        sessions.append(plain)
        assert _sees_nothing(plain, 1.0)
    finally:
        for s in sessions:
            s.close()
        recorder.stop()
        plant.stop()
        controller.stop()
    assert plant.poll() == 0 and recorder.poll() == 0
    assert not descendants()


@pytest.mark.hil
def test_a_router_with_the_same_block_enforces_the_roles(tmp_path, free_ports) -> None:
    router_port, plant_port = free_ports(2)
    ca = Authority(tmp_path / "pki", "powerbeam-test-ca")
    acl = sec.access_control(RIG, {**ROLES, "router": ["gateway"]})
    configs = {who: str(sec.write_config(tmp_path / f"{who}.json5", acl, ca.tls(who)))
               for who in ("gateway", "plant", "controller")}
    router_ep = tls_endpoint(router_port)
    router = Child("router", [sys.executable, "-m", "powerbeam.cli", "router", "--zenoh-config", configs["gateway"],
                              "--listen", router_ep], tmp_path / "router.log")
    router.start()
    wait_listening(router, router_port)
    client = ("--zenoh-mode", "client", "--connect", router_ep)
    plant = service("plant", tmp_path, "plant", "--rig", RIG, "--zenoh-config", configs["plant"], *client,
                    "--listen", tls_endpoint(plant_port), "--set", "grid=64")
    controller = service("controller", tmp_path, "controller", "--rig", RIG, "--zenoh-config", configs["controller"],
                         *client, "--exchanges", "100", "--quiet")
    sessions = []
    try:
        assert wait_exit(controller, 120) == 0, (tmp_path / "controller.log").read_text()
        intruder = sec.secure(TransportConfig(mode="client", connect=(router_ep,)), ca.tls("intruder")).open()
        sessions.append(intruder)
        assert _sees_nothing(intruder, 1.0)
        theirs = intruder.declare_publisher(keys.command(RIG), **COMMAND_QOS)
        for seq in (1, 2, 3):
            theirs.put(encode_command(Command(seq=seq, frame_seq=seq - 1, control=np.array([5.0, 5.0]))))
        time.sleep(1.0)
        observer = sec.secure(TransportConfig(mode="client", connect=(router_ep,)), ca.tls("controller"))
        counters = {e["node"]: e for e in rig_status(RIG, observer, 3.0)}["plant"]["counters"]
        assert counters["commands_accepted"] == 100 and counters["commands_rejected"] == 0
    finally:
        for s in sessions:
            s.close()
        controller.stop()
        plant.stop()
        router.stop()
    assert plant.poll() == 0 and router.poll() == 0
    assert not descendants()


@pytest.mark.hil
def test_the_view_role_gets_the_latest_frame_and_nothing_else(tmp_path, free_port) -> None:
    """Under the generated ACL (user/password), a session of the ``view`` role is answered the plant's latest
    frame; a session of no role is not, and the view's commands never reach the plant."""
    users = sec.write_password_file(tmp_path / "users.txt", {"viewer": "v-secret", "intruder": "i-secret"})
    acl = sec.access_control(RIG, {"plant": ["plant"], "view": ["viewer"]}, identity="username")
    config = sec.write_config(tmp_path / "plant.json5", acl, sec.user_password(dictionary_file=users))
    endpoint = f"tcp/127.0.0.1:{free_port}"
    plant = service("plant", tmp_path, "plant", "--rig", RIG, "--zenoh-config", str(config), "--listen", endpoint,
                    "--mode", "freerun", "--frame-rate", "100")
    sessions = []
    try:
        view = sec.secure(TransportConfig(connect=(endpoint,)), sec.user_password("viewer", "v-secret")).open()
        intruder = sec.secure(TransportConfig(connect=(endpoint,)), sec.user_password("intruder", "i-secret")).open()
        sessions += [view, intruder]
        _wait_plant(view)

        def latest(session) -> list:
            return [r.ok for r in session.get(keys.latest_frame(RIG), timeout=2) if r.ok is not None]

        deadline = time.monotonic() + 10
        while not (got := latest(view)):
            assert time.monotonic() < deadline, "the view role got no latest frame"
            time.sleep(0.1)
        assert decode_frame(got[0].payload.to_bytes()).seq >= 1
        assert latest(intruder) == []
        view.put(keys.command(RIG), encode_command(Command(seq=1, frame_seq=0, control=np.array([1.0, 1.0]))))
        time.sleep(0.5)
        status = [r.ok for r in view.get(keys.status(RIG, "plant"), timeout=2) if r.ok is not None]
        assert status and decode_status(status[0].payload.to_bytes()).counters.get("commands_accepted", 0) == 0
    finally:
        for s in sessions:
            s.close()
        plant.stop()
    assert plant.poll() == 0, (tmp_path / "plant.log").read_text()

"""Secured remote access through the rig's router (configs/zenoh-remote.json5), tested for real:
mutual TLS with a throwaway CA, user/password authentication and the access-control list."""

from __future__ import annotations

import datetime
import ipaddress
import socket
import time
import uuid
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from spinemotion.bus import Bus, free_port, open_router
from spinemotion.config import ZenohSettings
from spinemotion.errors import BusError, DeviceTimeoutError
from spinemotion.monitor import MonitorModel, attach
from spinemotion.msgs import CommandReply, RobotState, SimpleRequest

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


class Pki:
    """A throwaway certificate authority writing PEM files into a folder."""

    def __init__(self, folder: Path, title: str) -> None:
        self.folder = folder
        self.key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.UTC)
        self.cert = (
            x509.CertificateBuilder().subject_name(_name(title)).issuer_name(_name(title))
            .public_key(self.key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(hours=2))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                key_encipherment=False, data_encipherment=False, key_agreement=False,
                encipher_only=False, decipher_only=False), critical=True)
            .sign(self.key, hashes.SHA256())
        )
        self.ca_path = folder / f"{title}-ca.pem"
        self.ca_path.write_bytes(self.cert.public_bytes(serialization.Encoding.PEM))

    def issue(self, cn: str) -> tuple[Path, Path]:
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.UTC)
        cert = (
            x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(self.cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(hours=2))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                critical=False)
            .sign(self.key, hashes.SHA256())
        )
        cert_path, key_path = self.folder / f"{cn}.pem", self.folder / f"{cn}.key"
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
        return cert_path, key_path


PASSWORDS = {"rig": "rig-pw", "operator": "op-pw", "monitor": "mon-pw"}


@pytest.fixture
def secured_rig(tmp_path):
    pki = Pki(tmp_path, "rig")
    certs = {cn: pki.issue(cn) for cn in ("router", "operator", "monitor")}
    (tmp_path / "rogue").mkdir()
    rogue = Pki(tmp_path / "rogue", "rogue")  # same common name as the monitor, another CA
    certs["rogue-monitor"] = rogue.issue("monitor")
    credentials = tmp_path / "credentials.txt"
    credentials.write_text("".join(f"{user}:{pw}\n" for user, pw in PASSWORDS.items()))
    tcp_port, tls_port = free_port(), free_port()
    router = open_router(CONFIGS / "zenoh-remote.json5", {
        "listen/endpoints": [f"tcp/127.0.0.1:{tcp_port}", f"tls/127.0.0.1:{tls_port}"],
        "transport/link/tls/root_ca_certificate": str(pki.ca_path),
        "transport/link/tls/listen_certificate": str(certs["router"][0]),
        "transport/link/tls/listen_private_key": str(certs["router"][1]),
        "transport/auth/usrpwd/dictionary_file": str(credentials),
    })

    def station(role: str, password: str | None = None, cert: str | None = None,
                ca: Path = pki.ca_path) -> ZenohSettings:
        file = CONFIGS / ("zenoh-operator.json5" if role == "operator" else "zenoh-monitor.json5")
        cert_path, key_path = certs[cert or role]
        overrides = {
            "connect/endpoints": [f"tls/127.0.0.1:{tls_port}"],
            "transport/link/tls/root_ca_certificate": str(ca),
            "transport/link/tls/connect_certificate": str(cert_path),
            "transport/link/tls/connect_private_key": str(key_path),
            "transport/auth/usrpwd/user": role,
            "transport/auth/usrpwd/password": PASSWORDS[role] if password is None else password,
        }
        return ZenohSettings(config_file=file, overrides=overrides)

    node = ZenohSettings(config_file=CONFIGS / "zenoh-rig-node.json5", overrides={
        "connect/endpoints": [f"tcp/127.0.0.1:{tcp_port}"],
        "transport/auth/usrpwd/password": PASSWORDS["rig"],
    })
    yield {"station": station, "node": node, "rig": f"s{uuid.uuid4().hex[:6]}", "rogue_ca": rogue.ca_path}
    router.close()


def test_monitor_sees_data_but_cannot_command_the_robot(secured_rig):
    rig, station = secured_rig["rig"], secured_rig["station"]
    commands: list[str] = []

    def stop(request: SimpleRequest) -> CommandReply:
        commands.append(request.reason)
        return CommandReply(stamp_ns=time.time_ns(), accepted=True)

    with Bus(secured_rig["node"], rig, "robot") as robot, \
            Bus(station("monitor"), rig, "monitor") as monitor, \
            Bus(station("operator"), rig, "operator") as operator:
        robot.serve("stop", SimpleRequest, CommandReply, stop)
        robot.subscriber(f"spinemotion/{rig}/robot/cmd/**", SimpleRequest,
                         lambda msg: commands.append("put:" + msg.reason))
        model = MonitorModel()
        attach(monitor, model)
        time.sleep(1.0)
        state = robot.publisher("state", RobotState)
        for i in range(10):
            state.put(RobotState(stamp_ns=time.time_ns(), sequence=i))
            time.sleep(0.02)

        # the monitor's attempts: a query and a put on the command keys
        with pytest.raises(DeviceTimeoutError):
            monitor.call("robot", "stop", SimpleRequest(reason="monitor"), CommandReply, timeout_s=1.0)
        monitor.put_raw(monitor.keys.command_key("robot", "stop"),
                        SimpleRequest(reason="monitor").SerializeToString(), "spinemotion.msgs.SimpleRequest")
        time.sleep(0.5)
        assert commands == [], "a monitor reached the robot's command keys"

        reply = operator.call("robot", "stop", SimpleRequest(reason="operator"), CommandReply, timeout_s=3.0)
        assert reply.accepted and commands == ["operator"]
        deadline = time.monotonic() + 3
        while (model.robot is None or model.robot.sequence < 9) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert model.robot is not None and model.robot.sequence == 9
        assert "robot" in monitor.alive_nodes()


@pytest.mark.parametrize("case", ["wrong-password", "no-password", "rogue-certificate", "rogue-ca"])
def test_strangers_are_refused(secured_rig, case):
    station = secured_rig["station"]
    settings = {
        "wrong-password": lambda: station("monitor", password="guess"),
        "no-password": lambda: station("monitor", password=""),
        "rogue-certificate": lambda: station("monitor", cert="rogue-monitor"),
        "rogue-ca": lambda: station("monitor", ca=secured_rig["rogue_ca"]),
    }[case]()
    with pytest.raises(BusError, match="cannot open a Zenoh session"):
        Bus(settings, secured_rig["rig"], "intruder")


def _listening_addresses() -> list[str]:
    """Local addresses of this process's listening TCP sockets, read from /proc."""
    import os

    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        with open(table) as rows:
            for row in list(rows)[1:]:
                cols = row.split()
                if cols[3] != "0A" or cols[9] not in inodes:  # 0A: LISTEN
                    continue
                raw = bytes.fromhex(cols[1].split(":")[0])
                words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
                found.append(socket.inet_ntop(family, words))
    return found


def test_default_config_listens_on_loopback_only(rig_config):
    with Bus.from_config(rig_config, "a"), Bus.from_config(rig_config, "b"):
        addresses = _listening_addresses()
    assert addresses, "the sessions listen somewhere"
    assert all(ipaddress.ip_address(a).is_loopback for a in addresses), addresses

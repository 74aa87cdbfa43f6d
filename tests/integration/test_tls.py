"""The shipped TLS and access-control configs (docs/zenoh/) on loopback, with certificates made here."""

from __future__ import annotations

import datetime
import ipaddress
import json
import queue
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

pytestmark = pytest.mark.integration

x509 = pytest.importorskip("cryptography.x509")
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID  # noqa: E402

DOCS = Path(__file__).resolve().parents[2] / "docs" / "zenoh"
ROLES = ("egcvmap-worker", "egcvmap-vehicle", "egcvmap-planner")
TRIPS_KEY = "egcvmap/v1/trips/120203233230/1202032332303131012"
UPDATE_KEY = "egcvmap/v1/tiles/120203233230/1202032332303131012/update"
STATE_KEY = "egcvmap/v1/tiles/120203233230/1202032332303131012/state"
WAIT_S = 10.0


def _name(cn: str):
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_pair(directory: Path, stem: str, cert, key) -> None:
    (directory / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (directory / f"{stem}.key").write_bytes(key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))


def make_pki(directory: Path, ca_cn: str = "egcvmap-test-ca") -> Path:
    """A self-signed CA, a router certificate for 127.0.0.1, one client certificate per role."""
    directory.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(hours=1)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name(ca_cn)).issuer_name(_name(ca_cn))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, encipher_only=False,
                                       decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    (directory / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for cn in ("router", *ROLES):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(
                    [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                    critical=False)
                .add_extension(x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_pair(directory, cn, cert, key)
    return directory


def _set(config: zenoh.Config, key: str, value: object) -> None:
    config.insert_json5(key, json.dumps(value))


def router_config(pki: Path, acl: bool = False) -> zenoh.Config:
    config = zenoh.Config.from_file(str(DOCS / ("acl-router.json5" if acl else "tls-router.json5")))
    _set(config, "listen/endpoints", ["tls/127.0.0.1:0"])
    _set(config, "transport/link/tls/root_ca_certificate", str(pki / "ca.pem"))
    _set(config, "transport/link/tls/listen_private_key", str(pki / "router.key"))
    _set(config, "transport/link/tls/listen_certificate", str(pki / "router.pem"))
    assert json.loads(config.get_json("access_control/enabled")) is acl
    return config


def client_config(pki: Path, endpoint: str, role: str | None, ca: Path | None = None,
                  timeout_ms: int = 5000) -> zenoh.Config:
    config = zenoh.Config.from_file(str(DOCS / "tls-client.json5"))
    _set(config, "connect/endpoints", [endpoint])
    _set(config, "connect/timeout_ms", timeout_ms)
    _set(config, "transport/link/tls/root_ca_certificate", str(ca or pki / "ca.pem"))
    if role is None:
        _set(config, "transport/link/tls/enable_mtls", False)
        _set(config, "transport/link/tls/connect_private_key", None)
        _set(config, "transport/link/tls/connect_certificate", None)
    else:
        _set(config, "transport/link/tls/connect_private_key", str(pki / f"{role}.key"))
        _set(config, "transport/link/tls/connect_certificate", str(pki / f"{role}.pem"))
    return config


def tls_endpoint(router: zenoh.Session) -> str:
    for reply in router.get(f"@/{router.zid()}/router", timeout=5.0):
        if reply.ok is not None:
            locators = json.loads(reply.ok.payload.to_string())["locators"]
            return next(loc for loc in locators if loc.startswith("tls/"))
    raise AssertionError("the router reports no locators")


@pytest.fixture()
def opened() -> Iterator[list[zenoh.Session]]:
    sessions: list[zenoh.Session] = []
    yield sessions
    for session in reversed(sessions):
        session.close()


def _open(sessions: list[zenoh.Session], config: zenoh.Config) -> zenoh.Session:
    session = zenoh.open(config)
    sessions.append(session)
    return session


def _wait_matching(entity, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not entity.matching_status.matching:
        assert time.monotonic() < deadline, "no match"
        time.sleep(0.01)


def test_the_tls_configs_connect_and_carry_a_message(tmp_path: Path, opened: list[zenoh.Session]) -> None:
    pki = make_pki(tmp_path / "pki")
    router = _open(opened, router_config(pki))
    endpoint = tls_endpoint(router)
    assert endpoint.startswith("tls/127.0.0.1:")
    worker = _open(opened, client_config(pki, endpoint, "egcvmap-worker"))
    vehicle = _open(opened, client_config(pki, endpoint, "egcvmap-vehicle"))
    received: queue.Queue[bytes] = queue.Queue()
    worker.declare_subscriber(TRIPS_KEY, lambda s: received.put(s.payload.to_bytes()))
    publisher = vehicle.declare_publisher(TRIPS_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matching(publisher)
    publisher.put(b"trip over tls")
    assert received.get(timeout=WAIT_S) == b"trip over tls"


def test_clients_without_a_certificate_or_trusting_another_ca_are_refused(
        tmp_path: Path, opened: list[zenoh.Session]) -> None:
    pki = make_pki(tmp_path / "pki")
    stranger = make_pki(tmp_path / "other", ca_cn="another-ca")
    router = _open(opened, router_config(pki))
    endpoint = tls_endpoint(router)
    with pytest.raises(zenoh.ZError):  # mutual TLS: no client certificate
        _open(opened, client_config(pki, endpoint, None, timeout_ms=500))
    with pytest.raises(zenoh.ZError):  # the router's certificate is not from the trusted CA
        _open(opened, client_config(pki, endpoint, "egcvmap-vehicle", ca=stranger / "ca.pem", timeout_ms=500))
    with pytest.raises(zenoh.ZError):  # a certificate from another CA
        _open(opened, client_config(stranger, endpoint, "egcvmap-vehicle", ca=pki / "ca.pem", timeout_ms=500))


def _exchange(pki: Path, opened: list[zenoh.Session], acl: bool) -> dict[str, list]:
    """Legitimate traffic with forgeries in between; what each party received, in order."""
    router = _open(opened, router_config(pki, acl=acl))
    endpoint = tls_endpoint(router)
    worker = _open(opened, client_config(pki, endpoint, "egcvmap-worker"))
    vehicle = _open(opened, client_config(pki, endpoint, "egcvmap-vehicle"))
    planner = _open(opened, client_config(pki, endpoint, "egcvmap-planner"))
    inboxes: dict[str, queue.Queue[tuple[str, bytes]]] = {n: queue.Queue() for n in ROLES}
    for session, key, name in ((worker, "egcvmap/v1/trips/**", "egcvmap-worker"),
                               (worker, "egcvmap/v1/tiles/**", "egcvmap-worker"),
                               (planner, "egcvmap/v1/tiles/**", "egcvmap-planner"),
                               (vehicle, "egcvmap/v1/tiles/**", "egcvmap-vehicle")):
        inbox = inboxes[name]
        session.declare_subscriber(
            key, lambda s, inbox=inbox: inbox.put((str(s.key_expr), s.payload.to_bytes())),
            allowed_origin=zenoh.Locality.REMOTE)
    worker.declare_queryable(STATE_KEY, lambda q: q.reply(STATE_KEY, b"state"), complete=True)
    got: dict[str, list] = {n: [] for n in ROLES}

    def take(name: str) -> tuple[str, bytes]:
        item = inboxes[name].get(timeout=WAIT_S)
        got[name].append(item)
        return item

    trips = vehicle.declare_publisher(TRIPS_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matching(trips)
    if not acl:  # the planner's subscription known here first, or the forgery reaches no one
        forger = vehicle.declare_publisher(UPDATE_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        _wait_matching(forger)
    vehicle.put(UPDATE_KEY, b"forged update", congestion_control=zenoh.CongestionControl.BLOCK)
    trips.put(b"trip")
    while take("egcvmap-worker") != (TRIPS_KEY, b"trip"):
        pass
    updates = worker.declare_publisher(UPDATE_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matching(updates)
    planner.put(TRIPS_KEY, b"forged trip", congestion_control=zenoh.CongestionControl.BLOCK)
    got["planner-state"] = [r.ok.payload.to_bytes() for r in planner.get(STATE_KEY, timeout=WAIT_S)
                            if r.ok is not None]
    got["vehicle-state"] = [r.ok.payload.to_bytes() for r in vehicle.get(STATE_KEY, timeout=1.0)
                            if r.ok is not None]
    updates.put(b"update")
    while take("egcvmap-planner") != (UPDATE_KEY, b"update"):
        pass
    trips.put(b"last trip")  # arrives after anything the forgeries could have caused
    while take("egcvmap-worker") != (TRIPS_KEY, b"last trip"):
        pass
    for name, inbox in inboxes.items():
        got[name] += list(inbox.queue)
    return got


def test_without_access_control_forgeries_get_through(tmp_path: Path, opened: list[zenoh.Session]) -> None:
    got = _exchange(make_pki(tmp_path / "pki"), opened, acl=False)
    assert (UPDATE_KEY, b"forged update") in got["egcvmap-planner"]
    assert (TRIPS_KEY, b"forged trip") in got["egcvmap-worker"]
    assert got["vehicle-state"] == [b"state"]


def test_the_access_control_config_confines_vehicles_and_planners(
        tmp_path: Path, opened: list[zenoh.Session]) -> None:
    got = _exchange(make_pki(tmp_path / "pki"), opened, acl=True)
    assert got["egcvmap-worker"] == [(TRIPS_KEY, b"trip"), (TRIPS_KEY, b"last trip")]
    assert got["egcvmap-planner"] == [(UPDATE_KEY, b"update")]
    assert got["planner-state"] == [b"state"]
    assert got["egcvmap-vehicle"] == []  # may not subscribe to tiles
    assert got["vehicle-state"] == []  # may not query the state


def _client_file(pki: Path, endpoint: str, role: str, path: Path) -> Path:
    """The shipped ``tls-client.json5`` with this test's endpoint and certificates."""
    text = (DOCS / "tls-client.json5").read_text()
    for example, actual in (("tls/router.example.net:7447", endpoint),
                            ("/etc/egcvmap/tls/ca.pem", str(pki / "ca.pem")),
                            ("/etc/egcvmap/tls/vehicle.key", str(pki / f"{role}.key")),
                            ("/etc/egcvmap/tls/vehicle.pem", str(pki / f"{role}.pem"))):
        assert example in text
        text = text.replace(example, actual)
    path.write_text(text)
    return path


@pytest.mark.slow
def test_a_worker_process_serves_vehicles_and_planners_over_tls_with_access_control(
        tmp_path: Path, opened: list[zenoh.Session]) -> None:
    from egcvmap_stream.codec import decode_tile_update
    from egcvmap_stream.tiles import split_trip
    from egcvmap_stream.vehicle import VehiclePublisher

    from .conftest import accepted_once, row_of_tiles, synthetic_trip, wait_for
    from .processes import Service

    pki = make_pki(tmp_path / "pki")
    router = _open(opened, router_config(pki, acl=True))
    endpoint = tls_endpoint(router)
    config = _client_file(pki, endpoint, "egcvmap-worker", tmp_path / "worker.json5")
    worker = Service(["worker", "--zenoh-config", str(config), "--state-dir", str(tmp_path / "state"),
                      "--worker-id", "tls-worker", "--debounce-ms", "20", "--max-pending-trips", "1",
                      "--metrics-interval", "0"])
    try:
        worker.wait_line(r"egcvmap worker tls-worker .* serving", 60.0)
        tile = row_of_tiles(1)[0]
        batch = next(b for b in split_trip(synthetic_trip([tile], 0, seed=51)) if b.tile == tile)
        vehicle_session = _open(opened, client_config(pki, endpoint, "egcvmap-vehicle"))
        planner = _open(opened, client_config(pki, endpoint, "egcvmap-planner"))
        with VehiclePublisher(vehicle_session) as vehicle:
            ack = vehicle.publish_batch_acked(batch, retries=20, timeout_s=1.0)
        assert accepted_once(ack), ack
        state_key = f"egcvmap/v1/tiles/{tile[:12]}/{tile}/state"

        def state_from(session: zenoh.Session) -> list:
            return [decode_tile_update(r.ok.payload.to_bytes()) for r in session.get(state_key, timeout=2.0)
                    if r.ok is not None]

        assert wait_for(lambda: [u.trip_ids for u in state_from(planner)] == [(batch.trip_id,)], 30.0)
        assert state_from(vehicle_session) == []  # vehicles may not read the map
    finally:
        worker.stop()

"""The multi-host Zenoh configs (deploy/zenoh/secure/) do what they say, on 127.0.0.1.

The router and client configs are built by the same functions that write the committed files
(``scripts/gen_zenoh_configs.py``), with a test CA and router certificate made here by the
``openssl`` CLI and random passwords. Shown: a client with the right password connects over
TLS and its messages flow; a wrong password (or an unknown user) is refused at open(); a
publish the ACL forbids (the sim publishing policy weights) is dropped by the router while the
sim's own topics still flow; a client that does not trust the CA cannot connect.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from dagcraft import topics
from dagcraft.bus import Bus, free_port, wait_for
from dagcraft.proto import pb

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")


def _generator():
    spec = importlib.util.spec_from_file_location(
        "gen_zenoh_configs", ROOT / "scripts" / "gen_zenoh_configs.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


GEN = _generator()


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test CA and a router certificate for 127.0.0.1 / localhost, plus a password file."""
    d = tmp_path_factory.mktemp("pki")
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
             "ca.pem", "-days", "2", "-subj", "/CN=dagcraft test CA", cwd=d)  # fmt: skip
    (d / "san.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out",
             "router.csr", "-subj", "/CN=localhost", cwd=d)  # fmt: skip
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "router.pem", "-days", "2", "-extfile", "san.cnf", cwd=d)  # fmt: skip
    passwords = {user: secrets.token_urlsafe(16) for user in GEN.USERS}
    (d / "passwords.txt").write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    (d / "passwords.json").write_text(json.dumps(passwords))
    return d


@pytest.fixture(scope="module")
def router(pki: Path):
    import zenoh

    ep = f"tls/127.0.0.1:{free_port()}"
    text = GEN.secure_router(ep, secrets_dir=str(pki))
    session = zenoh.open(zenoh.Config.from_json5(text))
    yield ep
    session.close()


def _client(pki: Path, router: str, user: str, password: str | None = None, **kw) -> Bus:
    import zenoh

    passwords = json.loads((pki / "passwords.json").read_text())
    text = GEN.secure_client(user, router, passwords.get(user, "") if password is None
                             else password, secrets_dir=str(pki))  # fmt: skip
    cfg = json.loads(text)
    cfg["connect"]["timeout_ms"] = kw.get("timeout_ms", 3000)
    cfg.update(kw.get("override", {}))
    return Bus(zenoh.Config.from_json5(json.dumps(cfg)), name=user)


def test_every_generated_config_keeps_the_network_rule() -> None:
    for name, text in GEN.generate().items():
        cfg = json.loads(text)
        assert cfg["scouting"]["multicast"]["enabled"] is False, name
        for ep in cfg["listen"]["endpoints"] + cfg["connect"]["endpoints"]:
            assert ep.split("/")[0] in ("tcp", "tls"), (name, ep)
        if name.startswith("secure/"):
            assert all(ep.startswith("tls/") for ep in cfg["connect"]["endpoints"]), name
    secure = json.loads(GEN.generate()["secure/router.json5"])
    assert secure["access_control"]["enabled"] and secure["access_control"][
        "default_permission"] == "deny"  # fmt: skip
    assert secure["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]


def test_right_password_connects_and_flows_over_tls(pki: Path, router: str) -> None:
    with _client(pki, router, "sim") as sim, _client(pki, router, "learner") as learner:
        got: list[pb.RolloutBatch] = []
        learner.subscribe(topics.ROLLOUT.subscription("r"), lambda k, m: got.append(m))
        key = topics.ROLLOUT.key("r", worker=0)
        assert wait_for(lambda: (sim.publish(key, pb.RolloutBatch(worker=0)), got)[1], 10.0, 0.1)


def test_every_user_may_flush_before_it_closes(pki: Path, router: str) -> None:
    """Bus.close's flush is a query on dagcraft/_flush/...; the ACL lets every user send it,
    so closing waits one round trip, not FLUSH_TIMEOUT_S."""
    for user in GEN.USERS:
        with _client(pki, router, user) as bus:
            t0 = time.monotonic()
            assert bus.flush(timeout_s=5.0) is True, user
            assert time.monotonic() - t0 < 1.0, user


@pytest.mark.parametrize(("user", "password"), [("sim", "wrong"), ("nobody", "x"), ("sim", "")])
def test_wrong_password_is_refused(pki: Path, router: str, user: str, password: str) -> None:
    with pytest.raises(ConnectionError):
        _client(pki, router, user, password, timeout_ms=1500).close()


def test_a_forbidden_publish_is_dropped(pki: Path, router: str) -> None:
    """The sim may publish rollouts but not policy weights: the router drops the latter."""
    with (
        _client(pki, router, "sim") as sim,
        _client(pki, router, "learner") as learner,
        _client(pki, router, "monitor") as monitor,
        _client(pki, router, "sim") as other_sim,
    ):
        policy, rollout = topics.POLICY.key("r"), topics.ROLLOUT.key("r", worker=0)
        seen: list[str] = []
        policies: list[int] = []  # the versions of the policies the monitor got
        monitor.subscribe_raw("dagcraft/**", lambda k, p, s, t: seen.append(k) or (
            k == policy and policies.append(pb.PolicyWeights.FromString(p).version)))  # fmt: skip
        sims: list[pb.PolicyWeights] = []  # another sim process (its own session: a session
        # delivers its own puts to its own subscribers without the router)
        other_sim.subscribe(topics.POLICY.key("r"), lambda k, m: sims.append(m))
        # the learner's policy reaches the sim (allowed both ways) ...
        assert wait_for(lambda: (learner.publish(policy, pb.PolicyWeights(version=1)), sims)[1],
                        10.0, 0.1)  # fmt: skip
        # ... a policy from the sim reaches nobody, while its rollouts do
        for _ in range(5):
            sim.publish(policy, pb.PolicyWeights(version=666))
            sim.publish(rollout, pb.RolloutBatch(worker=0))
        assert wait_for(lambda: seen.count(rollout) >= 5, 10.0)
        assert all(m.version != 666 for m in sims)
        # the monitor saw only the learner's policies (it subscribed before the other sim, so
        # it may have heard more of the learner's puts: counts are not compared). The sim's
        # policies went out before its rollouts on the same link, so any that passed the router
        # would have arrived before the 5 rollouts did.
        assert policies and set(policies) == {1}, policies
        # and the commander cannot publish rollouts either
        with _client(pki, router, "commander") as commander:
            for _ in range(3):
                commander.publish(rollout, pb.RolloutBatch(worker=9))
            sim.publish(rollout, pb.RolloutBatch(worker=0))
            assert wait_for(lambda: seen.count(rollout) >= 6, 10.0)
        assert seen.count(rollout) == 6


def test_a_client_without_the_ca_cannot_connect(pki: Path, router: str, tmp_path: Path) -> None:
    other = tmp_path / "other"
    other.mkdir()
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
             "ca.pem", "-days", "2", "-subj", "/CN=another CA", cwd=other)  # fmt: skip
    override = {"transport": {"auth": {"usrpwd": {"user": "sim", "password": "x"}},
                              "link": {"tls": {"root_ca_certificate": str(other / "ca.pem")}}}}  # fmt: skip
    with pytest.raises(ConnectionError):
        _client(pki, router, "sim", timeout_ms=1500, override=override).close()


# ---- every listener of a service binds 127.0.0.1 unless configured -------------------------------


def _listening_addresses() -> set[tuple[str, int]]:
    """(address, port) of this process's listening TCP sockets (from /proc)."""
    inodes = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = set()
    for table, width in (("tcp", 8), ("tcp6", 32)):
        for line in Path(f"/proc/self/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # LISTEN, ours
                hexaddr, hexport = f[1].split(":")
                raw, port = bytes.fromhex(hexaddr), int(hexport, 16)
                if width == 8:
                    out.add((".".join(str(b) for b in raw[::-1]), port))
                else:
                    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
                    out.add((ipaddress.IPv6Address(words).compressed, port))
    return out


def test_every_listener_binds_loopback_by_default(tmp_path: Path) -> None:
    from dagcraft.bus import Router
    from dagcraft.service import ServiceConfig, ServiceContext

    before = _listening_addresses()
    names = {f.name for f in dataclasses.fields(ServiceConfig)}
    extra = {"metrics_port": 0} if "metrics_port" in names else {}  # a metrics server, default host
    with Router() as router, Bus.connect(router.endpoint, mode="peer") as peer:
        cfg = ServiceConfig(connect=router.endpoint, run_dir=str(tmp_path), **extra)
        ctx = ServiceContext("sim-0", cfg)
        try:
            opened = _listening_addresses() - before  # router, peer, metrics server
            assert len(opened) >= 2, opened
            assert {addr for addr, _ in opened} <= {"127.0.0.1", "::1"}, opened
        finally:
            ctx.close()
        assert peer is not None


# ---- a real service opens its bus from its Zenoh config file (ServiceConfig.zenoh_config) ------


def _service_config_file(pki: Path, router: str, tmp: Path, user: str, password: str) -> Path:
    path = tmp / f"client-{user}.json5"
    path.write_text(GEN.secure_client(user, router, password, secrets_dir=str(pki)))
    return path


def _inventory_report(run_id: str) -> pb.InventoryReport:
    """Two envs just reset (empty inventories): every agent asks for an option."""
    from dagcraft.config import load_config
    from dagcraft.world import load_world

    spec = load_world(load_config(str(ROOT / "configs" / "hrl_oracle.yaml")).world)
    k, a, n = 2, spec.n_agents, len(spec.items)
    return pb.InventoryReport(worker=0, n_agents=a, n_items=n, env_ids=[0, 1], request_ids=[1, 2],
                              inventory=[0] * (k * n), options=[0] * (k * a),
                              option_age=[0] * (k * a), triggers=[pb.TRIGGER_RESET] * (k * a))  # fmt: skip


def test_a_service_connects_through_the_secure_router_with_its_config(
    pki: Path, router: str, tmp_path: Path
) -> None:
    """The commander service (its real ``main``, in a thread) opens its bus from its
    ``client-commander.json5`` (TLS + its user) and answers a sim's report over the router."""
    import threading

    from dagcraft.service import ServiceConfig
    from dagcraft.services.commander.service import main as commander_main

    passwords = json.loads((pki / "passwords.json").read_text())
    for user in ("commander", "sim"):
        _service_config_file(pki, router, tmp_path, user, passwords[user])
    template = str(tmp_path / "client-{service}.json5")
    cfg = ServiceConfig(config=str(ROOT / "configs" / "hrl_oracle.yaml"), run_id="sec",
                        run_dir=str(tmp_path / "run"), zenoh_config=template,
                        connect="tcp/127.0.0.1:1", metrics_port=-1)  # fmt: skip
    report = _inventory_report("sec")
    stop, rc = threading.Event(), []
    thread = threading.Thread(target=lambda: rc.append(commander_main(cfg, stop)), daemon=True)
    with Bus.connect("tcp/127.0.0.1:1", config_file=tmp_path / "client-sim.json5",
                     timeout_s=5.0, name="sim-0") as sim:  # fmt: skip
        answers: list[pb.OptionAssignment] = []
        sim.subscribe(topics.ASSIGNMENT.key("sec", worker=0), lambda k, m: answers.append(m))
        thread.start()
        try:
            key = topics.INVENTORY.key("sec", worker=0)
            assert wait_for(lambda: (sim.publish(key, report), answers)[1], 30.0, 0.2), rc
        finally:
            stop.set()
            thread.join(15.0)
    assert not thread.is_alive() and rc == [0]
    assert list(answers[0].env_ids) == list(report.env_ids)


def test_a_service_with_a_wrong_password_cannot_connect(
    pki: Path, router: str, tmp_path: Path
) -> None:
    from dagcraft.service import ServiceConfig, ServiceContext

    _service_config_file(pki, router, tmp_path, "commander", "not-the-password")
    cfg = ServiceConfig(zenoh_config=str(tmp_path / "client-{service}.json5"), run_id="sec",
                        run_dir=str(tmp_path), metrics_port=-1)  # fmt: skip
    with pytest.raises(ConnectionError) as info:
        ServiceContext("commander", cfg)
    text = str(info.value)
    assert "client-commander.json5" in text and "refused the login" in text
    assert "not-the-password" not in text  # no secret in the error


def test_a_config_file_with_multicast_scouting_is_refused(tmp_path: Path) -> None:
    cfg = json.loads(GEN.secure_client("sim", "tls/127.0.0.1:7447", "x", secrets_dir="/nope"))
    for value in (True, None):
        if value is None:
            del cfg["scouting"]["multicast"]  # Zenoh's default is on: not saying is refused too
        else:
            cfg["scouting"]["multicast"]["enabled"] = value
        path = tmp_path / "bad.json5"
        path.write_text(json.dumps(cfg))
        with pytest.raises(ValueError, match="multicast"):
            Bus.connect("tcp/127.0.0.1:1", config_file=path)

"""Trust on the bus: generated identities and access rules, enforced by Zenoh (a wrong
identity cannot connect, another vehicle's key expressions are denied) and checked by
every node (a message whose sender does not own its topic is dropped and counted)."""

import itertools
import json
import os
import subprocess
import sys
import textwrap
import threading
import time

import pytest
import zenoh

from coopcruise.bus.zenoh import access

from coopcruise.bus.wire import topics
from coopcruise.bus.wire.messages import Bye, Command, Diagnostics, Header, Hello, PlantState
from coopcruise.bus.log.recorder import read_log
from coopcruise.bus.zenoh.runtime import NodeRuntime
from coopcruise.bus.zenoh.bus import ZenohBus, ZenohEndpoints, free_ports, zenoh_config
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.emulate import emulate
from coopcruise.tools.metrics import compute_metrics
from coopcruise.tools.runlog import load_run
from coopcruise.tools.cli import main

from procs import endpoint, run_id as unique_run_id, wait_for_node
from runs import run_log, same_run


RUN = "r1"


def sample_topics(n):
    """One topic of every kind a run has, for an n-vehicle run."""
    out = [topics.meta(RUN), topics.end(RUN), topics.tick(RUN), topics.go(RUN)]
    for name in ["coordinator", "recorder", "plant", *(topics.agent(i) for i in range(n))]:
        out += [topics.hello(RUN, name), topics.bye(RUN, name), topics.net_events(RUN, name)]
    for i in range(n):
        out += [topics.state(RUN, i), topics.command(RUN, i), topics.plan(RUN, i), topics.done(RUN, topics.agent(i))]
    return out


@pytest.mark.parametrize("n", [1, 4, 11])
def test_the_rules_let_each_role_publish_exactly_what_it_owns(n):
    """Generated from the roles, read back by an independent matcher: a role may put on a
    topic iff the decoding check (topics.owner, written separately as patterns) names it."""
    rules = access.acl(access.roles(n))
    for topic in sample_topics(n):
        owner = topics.owner(topic)
        owner = owner[: -len("/net")] if owner.endswith("/net") else owner  # a node publishes its own net events
        for role in access.roles(n):
            assert access.allowed(rules, role, topic) == (role == owner), (role, topic)


def test_keys_are_private_and_fresh(tmp_path):
    a = access.write_keys(tmp_path / "a", access.roles(2))
    b = access.write_keys(tmp_path / "b", access.roles(2))
    assert oct(a.stat().st_mode & 0o777) == "0o700"
    assert all(oct(f.stat().st_mode & 0o777) == ("0o700" if f.is_dir() else "0o600") for f in a.rglob("*"))
    # what each node mounts (compose): its own credentials and the authority, nothing else
    assert {f.name for f in (a / access.NODES / "agent-1").iterdir()} == {"agent-1.json", access.CA}
    assert (a / access.NODES / "agent-1" / "agent-1.json").read_text() == (a / "agent-1.json").read_text()
    assert not (a / access.NODES / "router").exists()
    assert (a / "credentials.txt").read_text() != (b / "credentials.txt").read_text()
    assert {ln.split(":")[0] for ln in (a / "credentials.txt").read_text().split()} == {
        access.user(r) for r in access.roles(2)}
    assert {access.CA, access.ROUTER_CERT, access.ROUTER_KEY} <= {f.name for f in a.iterdir()}
    # the launcher's folder for a bus on loopback: no router, so no certificate
    c = access.write_keys(tmp_path / "c", access.roles(2), tls=False)
    assert {f.name for f in c.iterdir()} == {access.DICTIONARY, access.ACL} | {
        f"{access.user(r)}.json" for r in access.roles(2)}
    assert "transport/link/tls/root_ca_certificate" not in access.zenoh_auth(c, "plant")


def _session(port, keys, name, mode="client", link="tcp"):
    ep = ZenohEndpoints(mode=mode, connect=(f"{link}/127.0.0.1:{port}",), gossip=False, keys=str(keys) if keys else None)
    conf = zenoh_config(ep, name)
    # a refused session gives up soon, a peer as a client does (its open fails)
    conf.insert_json5("connect/timeout_ms", '{"client": 2000, "peer": 2000}')
    conf.insert_json5("connect/exit_on_failure", '{"client": true, "peer": true}')
    return zenoh.open(conf)


_HELLO_SEQ = itertools.count()  # every hello a new number: a node's gate drops a repeat


def _through(s, who, heard, timeout=10.0):
    """Put a hello of `who` on `s` until the subscriber has one more of them (`heard()`:
    how many it has): the route is there, and everything `s` put before has arrived or
    been denied (one session's puts arrive in order)."""
    before = heard()
    deadline = time.monotonic() + timeout
    while heard() == before:
        assert time.monotonic() < deadline, f"no hello of {who} got through"
        h = Header(run_id=RUN, sender=who, seq=next(_HELLO_SEQ), step=0, t=0.0)
        s.put(topics.hello(RUN, who), Hello(header=h, heard=[], pid=1).model_dump_json())
        pause = time.monotonic() + 0.2
        while heard() == before and time.monotonic() < pause:
            time.sleep(0.005)


def _hellos(got):
    """How many of `got`'s (topic, ...) are hellos; and `got` without them."""
    return sum(1 for g in got if g[0].endswith("/hello")), [g for g in got if not g[0].endswith("/hello")]


def _command(vehicle, sender, seq=0):
    return Command(header=Header(run_id=RUN, sender=sender, seq=seq, step=seq, t=0.0), vehicle=vehicle, u=9.0)


@pytest.mark.zenoh
@pytest.mark.parametrize("mode", ["client", "peer"])
def test_zenoh_denies_another_vehicles_keys_and_refuses_a_wrong_identity(tmp_path, mode):
    keys = access.write_keys(tmp_path / "keys", access.roles(3))
    port = free_ports(1)[0]
    plant_ep = ZenohEndpoints(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), gossip=False, keys=str(keys))
    got = []
    with zenoh.open(zenoh_config(plant_ep, "plant")) as plant:
        plant.declare_subscriber(f"coopcruise/{RUN}/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
        for who in ("agent/1", "agent/2"):  # each puts on both vehicles' command topics
            with _session(port, keys, who, mode) as s:
                _through(s, who, lambda: _hellos(got)[0])
                for i in (1, 2):
                    s.put(topics.command(RUN, i), _command(i, who).model_dump_json())
                _through(s, who, lambda: _hellos(got)[0])
        # a wrong password, and no credentials at all: no connection
        stolen = tmp_path / "stolen"
        stolen.mkdir()
        (stolen / "agent-1.json").write_text(json.dumps({"user": "agent-1", "password": "guess"}))
        for k in (stolen, None):  # (a peer, too, is told to give up when it cannot connect)
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                _session(port, k, "agent/1", mode)
    assert [(t.split("/", 2)[2], json.loads(p)["header"]["sender"]) for t, p in _hellos(got)[1]] == [
        ("vehicle/1/command", "agent/1"), ("vehicle/2/command", "agent/2")]


@pytest.mark.zenoh
def test_a_node_drops_and_counts_a_message_whose_sender_does_not_own_its_topic():
    port = free_ports(1)[0]
    a = zenoh.open(zenoh_config(ZenohEndpoints(listen=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    b = zenoh.open(zenoh_config(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{port}",), gossip=False)))
    try:
        bus = ZenohBus(a, time.monotonic)
        bus.subscribe(f"coopcruise/{RUN}/**")
        bus.subscribe("coopcruise/r2/**")
        rt = NodeRuntime(bus, RUN, "plant", os.getpid())
        diagnostics = topics.diagnostics(RUN, "plant")
        read: list = []  # what the node took, but its own diagnostics

        def heard() -> int:
            for inc in rt.drain():
                if inc.topic != diagnostics:  # its own report of its first drop (two sessions race)
                    read.append(inc)
            return sum(isinstance(i.msg, Hello) for i in read)

        _through(b, "agent/1", heard)  # b's puts reach the node
        state = PlantState(header=Header(run_id=RUN, sender="plant", seq=0, step=0, t=0.0), vehicle=1, x=(0.0, 0.0),
                           u_applied=0.0, speed=25.0, gap=20.0)
        bad = [(topics.command(RUN, 1), _command(1, "agent/2")),  # agent 2 speaking for vehicle 1
               (topics.command(RUN, 2), _command(1, "agent/2")),  # vehicle 1's command on agent 2's topic
               (topics.state(RUN, 1), state.model_copy(update={"header": state.header.model_copy(update={"sender": "agent/1"})})),
               (topics.command("r2", 1), _command(1, "agent/1").model_copy(update={"header": Header(
                   run_id="r2", sender="agent/1", seq=0, step=0, t=0.0)}))]
        good = [(topics.command(RUN, 1), _command(1, "agent/1")), (topics.state(RUN, 1), state)]
        for topic, msg in bad + good:
            b.put(topic, msg.model_dump_json())
        read.clear()
        _through(b, "agent/1", heard)  # and everything b put before
        assert [(i.topic, i.msg) for i in read if not isinstance(i.msg, Hello)] == good
        counts = {"sender does not own the topic": 2, "vehicle does not match the topic": 1, "another run": 1}
        assert rt.reporter.rejected == counts
        rt.reporter.report(1.0)  # what the diagnostics topic (and the recorder) gets
        deadline = time.monotonic() + 10
        reports = []
        while not reports and time.monotonic() < deadline:
            inc = rt.get(timeout=0.1)
            if inc is not None and inc.topic == diagnostics and inc.msg.rejected == counts:
                reports.append(inc.msg)
        assert reports
    finally:
        b.close()
        a.close()


INTRUDER = textwrap.dedent("""
    import json, sys, time, zenoh
    from coopcruise.bus.wire import topics
    from coopcruise.bus.wire.messages import Command, Header
    from coopcruise.bus.zenoh.bus import ZenohEndpoints, zenoh_config
    endpoint, keys, name, run_id, seconds = sys.argv[1:6]
    ep = ZenohEndpoints(mode="client", connect=(endpoint,), gossip=False, keys=keys or None)
    conf = zenoh_config(ep, name)
    conf.insert_json5("connect/timeout_ms", '{"client": 10000}')  # the plant may still be starting
    try:
        s = zenoh.open(conf)
    except zenoh.ZError:
        print("refused"); sys.exit(0)
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < float(seconds):
        for step in range(0, 400):  # vehicle 1 told to brake hard at every step
            h = Header(run_id=run_id, sender="agent/1", seq=10_000 + n, step=step, t=step * 0.1)
            s.put(topics.command(run_id, 1), Command(header=h, vehicle=1, u=-30.0).model_dump_json())
            n += 1
        time.sleep(0.01)
    print(f"sent {n}")
""")


@pytest.mark.procs
@pytest.mark.slow
def test_intruders_do_not_change_a_lockstep_run(tmp_path):
    """Agent 2's credentials publishing vehicle 1's commands, and a stranger with a wrong
    password, during a lockstep run: its states equal simulate's bit for bit."""
    keys = access.write_keys(tmp_path / "keys", access.roles(4))
    stolen = tmp_path / "stolen"
    stolen.mkdir()
    (stolen / "agent-2.json").write_text((keys / "agent-2.json").read_text())  # agent 2's own credentials only
    (stolen / "agent-1.json").write_text(json.dumps({"user": "agent-1", "password": "guess"}))
    over = ["duration_s=8"]
    sc = load_scenario("paper-emu-nonsymmetric", over)
    run_id = unique_run_id("intruded")
    reports = {}

    def intrude():
        ep = endpoint(wait_for_node(run_id, "plant")[1])  # what an intruder on the host can see
        for who in ("agent/2", "agent/1"):
            r = subprocess.run([sys.executable, "-c", INTRUDER, ep, str(stolen), who, run_id, "3"],
                               capture_output=True, text=True, timeout=60)
            reports[who] = r.stdout.strip() or r.stderr[-300:]

    t = threading.Thread(target=intrude)
    t.start()
    out = tmp_path / "run.mcap"
    s = emulate(sc, clock="lockstep", out=out, run_id=run_id, timeout=30, keys=keys)
    t.join()
    assert s.reason == "completed"
    assert reports["agent/2"].startswith("sent ") and int(reports["agent/2"].split()[1]) > 1000, reports
    assert reports["agent/1"] == "refused", reports
    same_run(run_log("paper-emu-nonsymmetric", *over), out)
    # the plant, the peer the intruder dialled, denied its puts and counted them
    last = {}
    for lm in read_log(out):
        if isinstance(lm.msg, (Bye, Diagnostics)):
            last[lm.msg.header.sender] = dict(lm.msg.rejected)
    denied = last["plant"].pop("denied by Zenoh: put by agent-2 on agent/1's topic", 0)
    assert 0 < denied <= int(reports["agent/2"].split()[1]), last
    # and nothing else is counted: not the permissions Zenoh works out for each declaration
    assert set(last) >= {"plant", "coordinator", "agent/0", "agent/3"} and not any(last.values()), last
    m = compute_metrics(load_run(out))  # what `coopcruise metrics` says of it
    assert (m["messages_denied"], m["messages_rejected"]) == (denied, 0)


@pytest.mark.procs
@pytest.mark.parametrize("rust_log", ["", "info"])
def test_the_compose_router_authenticates_clients_and_applies_the_rules(tmp_path, rust_log):
    """The compose topology: a `coopcruise router` holding the keys folder, nodes as
    clients holding only their own credentials. It counts what it denies, whatever
    RUST_LOG asks it to show."""
    keys = access.write_keys(tmp_path / "keys", access.roles(3))
    own = {}
    for name in ("recorder", "agent/1", "agent/2"):
        d = tmp_path / access.user(name)
        d.mkdir()
        (d / f"{access.user(name)}.json").write_text((keys / f"{access.user(name)}.json").read_text())
        own[name] = d
    port = free_ports(1)[0]
    router = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "router", "--listen",
                               f"tcp/127.0.0.1:{port}", "--zenoh-keys", str(keys), "--run-id", RUN],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              env={**os.environ, "RUST_LOG": rust_log})
    got, diagnostics = [], []

    def take(sample):
        topic, msg = str(sample.key_expr).split("/", 2)[2], json.loads(sample.payload.to_bytes())
        if topic == "node/router/diagnostics":
            diagnostics.append(msg)
        else:
            got.append((topic, msg["header"]["sender"]))

    try:
        while "access rules on" not in (line := router.stdout.readline()):
            assert line, "the router ended"
        with _session(port, own["recorder"], "recorder") as rec:
            rec.declare_subscriber(f"coopcruise/{RUN}/**", take)
            for who in ("agent/1", "agent/2"):
                with _session(port, own[who], who) as s:
                    _through(s, who, lambda: _hellos(got)[0])
                    for i in (1, 2):
                        s.put(topics.command(RUN, i), _command(i, who).model_dump_json())
                    _through(s, who, lambda: _hellos(got)[0])
            with pytest.raises(zenoh.ZError):  # agent 1's name with agent 2's password
                (own["agent/2"] / "agent-1.json").write_text(json.dumps(
                    {"user": "agent-1", "password": json.loads((keys / "agent-2.json").read_text())["password"]}))
                _session(port, own["agent/2"], "agent/1")
            deadline = time.monotonic() + 5  # the router says what it denied within a second
            while sum(diagnostics[-1]["rejected"].values()) < 2 if diagnostics else True:
                assert time.monotonic() < deadline, diagnostics
                time.sleep(0.1)
    finally:
        router.terminate()
        said = router.communicate(timeout=10)[0]
    assert _hellos(got)[1] == [("vehicle/1/command", "agent/1"), ("vehicle/2/command", "agent/2")]
    # the attempts Zenoh denied are counted where it denied them, by who tried whose topic
    denied = {"denied by Zenoh: put by agent-1 on agent/2's topic": 1, "denied by Zenoh: put by agent-2 on agent/1's topic": 1}
    assert diagnostics[-1]["rejected"] == denied and diagnostics[-1]["header"]["sender"] == "router"
    assert all(f"router: {r}" in said for r in denied), said
    assert "is authorized" not in said  # the decisions it reads to count are not shown
    assert ("INFO" in said) == (rust_log == "info")  # what RUST_LOG asks for is


def test_the_router_certificate_is_valid_for_its_names_under_the_runs_authority_only(tmp_path):
    """Checked with Python's own TLS (OpenSSL), not Zenoh's: a handshake with the router's
    certificate succeeds for the names compose uses, under this folder's authority only."""
    import socket
    import ssl

    a = access.write_keys(tmp_path / "a", access.roles(2))
    b = access.write_keys(tmp_path / "b", access.roles(2))
    server = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server.load_cert_chain(a / access.ROUTER_CERT, a / access.ROUTER_KEY)

    def handshake(ca, name) -> bool:
        listener = socket.create_server(("127.0.0.1", 0))
        port = listener.getsockname()[1]

        def serve():
            conn, _ = listener.accept()
            try:
                server.wrap_socket(conn, server_side=True).close()
            except (ssl.SSLError, OSError):
                conn.close()

        t = threading.Thread(target=serve)
        t.start()
        client = ssl.create_default_context(cafile=str(ca))
        try:
            with socket.create_connection(("127.0.0.1", port)) as raw, client.wrap_socket(raw, server_hostname=name):
                return True
        except ssl.SSLCertVerificationError:
            return False
        finally:
            t.join(timeout=10)
            listener.close()

    assert all(handshake(a / access.CA, n) for n in ("router", "localhost", "127.0.0.1"))
    assert not handshake(a / access.CA, "agent-1")  # not a name the certificate is for
    assert not handshake(b / access.CA, "router")  # another run's authority
    assert (a / access.CA).read_text() != (b / access.CA).read_text()
    assert not handshake(a / access.CA, "bench-3.lab") and not handshake(a / access.CA, "10.1.2.3")
    # several hosts: `coopcruise keys --router-host NAME`, the names the nodes dial the router by
    assert main(["keys", "--vehicles", "2", "--out", str(tmp_path / "c"), "--router-host", "bench-3.lab",
                 "--router-host", "10.1.2.3"]) == 0
    c = tmp_path / "c"
    server.load_cert_chain(c / access.ROUTER_CERT, c / access.ROUTER_KEY)
    assert all(handshake(c / access.CA, n) for n in ("bench-3.lab", "10.1.2.3", "router", "127.0.0.1"))
    assert not handshake(c / access.CA, "bench-4.lab")


@pytest.mark.procs
def test_links_to_the_compose_router_are_tls_and_check_its_certificate(tmp_path):
    """A router listening on tls/ with the keys folder: a client holding its credentials
    and the run's authority connects and is heard; one holding another run's authority, or
    dialling plain tcp/, is refused."""
    keys = access.write_keys(tmp_path / "keys", access.roles(3))
    other = access.write_keys(tmp_path / "other", access.roles(3))
    own = {}
    for name, ca in (("recorder", keys), ("agent/1", keys), ("agent/2", other)):
        d = tmp_path / access.user(name)
        d.mkdir()
        (d / f"{access.user(name)}.json").write_text((keys / f"{access.user(name)}.json").read_text())
        (d / access.CA).write_text((ca / access.CA).read_text())
        own[name] = d
    port = free_ports(1)[0]
    router = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "router", "--listen",
                               f"tls/127.0.0.1:{port}", "--zenoh-keys", str(keys)], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    got = []
    try:
        while "access rules on" not in (line := router.stdout.readline()):
            assert line, "the router ended"
        with _session(port, own["recorder"], "recorder", link="tls") as rec:
            rec.declare_subscriber(f"coopcruise/{RUN}/**", lambda s: got.append((str(s.key_expr).split("/", 2)[2],)))
            with _session(port, own["agent/1"], "agent/1", link="tls") as s:
                _through(s, "agent/1", lambda: _hellos(got)[0])
                s.put(topics.command(RUN, 1), _command(1, "agent/1").model_dump_json())
                _through(s, "agent/1", lambda: _hellos(got)[0])
            with pytest.raises(zenoh.ZError):  # the right password, another run's authority
                _session(port, own["agent/2"], "agent/2", link="tls")
            with pytest.raises(zenoh.ZError):  # plain TCP to the TLS port
                _session(port, own["agent/1"], "agent/1")
    finally:
        router.terminate()
        router.wait(timeout=10)
    assert _hellos(got)[1] == [("vehicle/1/command",)]


@pytest.mark.procs
def test_with_mutual_tls_a_node_is_its_certificate(tmp_path):
    """`coopcruise keys --mtls`: no dictionary, no password; a router on tls/ applying the
    rules by certificate common name. Agent 1's certificate publishes on vehicle 1 and is
    heard; agent 2's cannot publish on vehicle 1 (Zenoh denies it, the router counts it); a
    certificate of another authority, agent 1's name and all, cannot connect."""
    keys, other = tmp_path / "keys", tmp_path / "other"
    assert main(["keys", "--vehicles", "3", "--mtls", "--out", str(keys)]) == 0
    assert main(["keys", "--vehicles", "3", "--mtls", "--out", str(other)]) == 0
    assert not (keys / access.DICTIONARY).exists() and not list(keys.glob("*.json"))[1:]  # acl.json only
    rules = json.loads((keys / access.ACL).read_text())
    assert all("cert_common_names" in sub and "usernames" not in sub for sub in rules["subjects"])
    own = {n: keys / access.NODES / access.user(n) for n in ("recorder", "agent/1", "agent/2")}  # what each mounts
    assert {f.name for f in own["agent/1"].iterdir()} == {"agent-1.pem", "agent-1-key.pem", access.CA}
    stranger = other / access.NODES / "agent-1"
    port = free_ports(1)[0]
    router = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "router", "--listen",
                               f"tls/127.0.0.1:{port}", "--zenoh-keys", str(keys), "--run-id", RUN],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    got, diagnostics = [], []

    def take(sample):
        topic, msg = str(sample.key_expr).split("/", 2)[2], json.loads(sample.payload.to_bytes())
        (diagnostics.append(msg) if topic == "node/router/diagnostics" else got.append((topic, msg["header"]["sender"])))

    try:
        while "access rules on" not in (line := router.stdout.readline()):
            assert line, "the router ended"
        with _session(port, own["recorder"], "recorder", link="tls") as rec:
            rec.declare_subscriber(f"coopcruise/{RUN}/**", take)
            for who in ("agent/1", "agent/2"):
                with _session(port, own[who], who, link="tls") as s:
                    _through(s, who, lambda: _hellos(got)[0])
                    s.put(topics.command(RUN, 1), _command(1, who).model_dump_json())
                    _through(s, who, lambda: _hellos(got)[0])
            with pytest.raises(zenoh.ZError):  # another authority's certificate
                _session(port, stranger, "agent/1", link="tls")
            deadline = time.monotonic() + 5
            while not diagnostics or sum(diagnostics[-1]["rejected"].values()) < 1:
                assert time.monotonic() < deadline, diagnostics
                time.sleep(0.1)
    finally:
        router.terminate()
        router.communicate(timeout=10)
    assert _hellos(got)[1] == [("vehicle/1/command", "agent/1")]
    assert diagnostics[-1]["rejected"] == {"denied by Zenoh: put by agent-2 on agent/1's topic": 1}


@pytest.mark.procs
def test_a_folder_of_mutual_tls_on_plain_links_is_one_line_and_status_2(tmp_path, capsys):
    """The local launcher's peers dial tcp/: certificates would authenticate nobody there."""
    keys = tmp_path / "keys"
    assert main(["keys", "--vehicles", "4", "--mtls", "--out", str(keys)]) == 0
    capsys.readouterr()
    assert main(["emulate", "paper-emu-nonsymmetric", "--keys", str(keys), "--set", "duration_s=1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "a folder of mutual TLS authenticates on tls/ links only, not tcp/" in err[0], err


@pytest.mark.procs
def test_a_tls_router_without_its_certificate_says_so_in_one_line(tmp_path):
    keys = access.write_keys(tmp_path / "keys", access.roles(2))
    (keys / access.ROUTER_KEY).unlink()
    r = subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", "router", "--listen", "tls/127.0.0.1:0",
                        "--zenoh-keys", str(keys)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [
        f"coopcruise: router: --listen tls/127.0.0.1:0: {keys / access.ROUTER_KEY}: no such file "
        "(a tls/ endpoint needs the keys folder of coopcruise keys, --zenoh-keys)"]


@pytest.mark.procs
def test_a_router_ends_on_sigterm_whichever_of_its_threads_takes_it(tmp_path):
    """The kernel hands a process's SIGTERM to any of its threads: one of Zenoh's must not
    leave the router serving (a main thread in signal.pause() is never woken)."""
    import ctypes
    import signal

    port = free_ports(1)[0]
    router = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "router", "--listen",
                               f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        while "listening on" not in (line := router.stdout.readline()):
            assert line, "the router ended"
        others = sorted(int(t) for t in os.listdir(f"/proc/{router.pid}/task") if int(t) != router.pid)
        assert others, "a Zenoh session runs threads of its own"
        tgkill = 234 if os.uname().machine == "x86_64" else 131  # the syscall's number (aarch64: 131)
        assert ctypes.CDLL(None, use_errno=True).syscall(tgkill, router.pid, others[0], signal.SIGTERM) == 0
        assert router.wait(timeout=10) == 0
    finally:
        router.kill()
        router.wait()

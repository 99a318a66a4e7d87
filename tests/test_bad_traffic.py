"""Bad traffic on a running emulation's own topics: random bytes, JSON off its schema,
messages carrying NaN or infinity, naming another run, from a sender that does not own
the topic, for another vehicle than their topic's, and replays of real messages (old
sequence numbers). Every node drops them, counts them by reason (in its diagnostics and
its bye, both in the log) and goes on: a lockstep run ends bit for bit as without them."""

import json
import subprocess
import sys
import textwrap
import threading

import pytest

from coopcruise.bus.wire.messages import Bye, Diagnostics
from coopcruise.bus.log.recorder import read_log
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.emulate import emulate

from runs import run_log, same_run
from procs import endpoint, nodes, run_id as unique_run_id, wait_for_node

pytestmark = [pytest.mark.slow, pytest.mark.procs]

FUZZER = textwrap.dedent('''
    import json, math, os, sys, time
    import zenoh
    from hypothesis import HealthCheck, given, settings, strategies as st
    from coopcruise.bus.wire import topics
    from coopcruise.bus.wire.messages import Command, Header, Plan, PlantState
    from coopcruise.bus.zenoh.bus import ZenohEndpoints, zenoh_config

    run_id, n = sys.argv[1], int(sys.argv[2])
    targets = [topics.command(run_id, i) for i in range(n)] + [topics.plan(run_id, i) for i in range(n)] + \\
              [topics.state(run_id, i) for i in range(n)] + [topics.go(run_id), topics.bye(run_id, "plant"),
                                                             topics.done(run_id, "agent/1")]
    planned = []  # (kind, topic, payload): drawn before the run, sent during it

    def put(kind, topic, payload):
        planned.append((kind, topic, payload))

    header = st.builds(Header, run_id=st.just(run_id), sender=st.sampled_from(["plant", "agent/0", "agent/1"]),
                       seq=st.integers(10**6, 10**7), step=st.integers(0, 200), t=st.floats(0, 20))
    floats = st.floats(-50, 50)
    command = st.builds(Command, header=header, vehicle=st.integers(0, n - 1), u=floats)
    state = st.builds(PlantState, header=header, vehicle=st.integers(0, n - 1), x=st.tuples(floats, floats),
                      u_applied=floats, speed=floats, gap=st.none() | floats)
    poison = st.sampled_from(["nan", "inf", "another run", "wrong sender", "wrong vehicle"])
    json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=8),
                               lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4),
                               max_leaves=12)

    @settings(max_examples=int(sys.argv[3]), deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.one_of(st.tuples(st.just("bytes"), st.binary(max_size=64)),
                     st.tuples(st.just("json"), json_values),
                     st.tuples(st.just("poisoned"), st.tuples(st.one_of(command, state), poison))),
           st.sampled_from(targets))
    def fuzz(item, topic):
        kind, body = item
        if kind == "bytes":
            return put("bytes", topic, body)
        if kind == "json":
            return put("json", topic, json.dumps(body))
        msg, how = body
        topic = (topics.command if isinstance(msg, Command) else topics.state)(run_id, msg.vehicle)
        owner = topics.owner(topic)
        h = msg.header.model_copy(update={"sender": owner})
        if how == "another run":
            topic, h = topic.replace(run_id, "elsewhere"), h.model_copy(update={"run_id": "elsewhere"})
        elif how == "wrong sender":
            h = h.model_copy(update={"sender": "agent/0" if owner != "agent/0" else "agent/1"})
        msg = msg.model_copy(update={"header": h})
        if how == "wrong vehicle":
            msg = msg.model_copy(update={"vehicle": (msg.vehicle + 1) % n})
        data = json.loads(msg.model_dump_json())
        if how in ("nan", "inf"):
            field = "u" if isinstance(msg, Command) else "speed"
            text = json.dumps(data).replace(f'"{field}": {json.dumps(data[field])}', f'"{field}": {"NaN" if how == "nan" else "-Infinity"}')
            return put(how, topic, text)
        put(how, topic, json.dumps(data))

    fuzz()  # every example drawn first, so that how fast Hypothesis draws them does not
    # decide how many reach the run: a fast lockstep run is over in a few seconds
    print("drawn", flush=True)  # the run starts only now (the test waits for this line)
    endpoints = sys.stdin.readline().split()  # the nodes' endpoints, once they are up

    def client(e):  # a node under load may listen only seconds after it started: try again until it does
        conf = zenoh_config(ZenohEndpoints(mode="client", connect=(e,), gossip=False))
        conf.insert_json5("connect/timeout_ms", '{"client": 2000}')
        until = time.monotonic() + 60
        while True:
            try:
                return zenoh.open(conf)
            except zenoh.ZError:
                if time.monotonic() > until:
                    raise

    sessions = [client(e) for e in endpoints]  # one to every node: the run's peers do not gossip
    seen = []  # real messages, to replay
    sessions[0].declare_subscriber(f"coopcruise/{run_id}/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes())))
    sent = {}

    def send(kind, topic, payload):
        if any(t.endswith("/run/end") for t, _ in seen):  # the run is over: nothing left to disturb
            return
        for s in sessions:
            s.put(topic, payload)
        sent[kind] = sent.get(kind, 0) + 1

    deadline = time.monotonic() + float(sys.argv[4])
    while time.monotonic() < deadline and len(seen) < 50:
        time.sleep(0.05)
    for kind, topic, payload in planned:
        send(kind, topic, payload)
    for topic, payload in list(seen):  # replays: every one an old sequence number by now
        if topic.endswith(("/state", "/command", "/plan")):
            send("replay", topic, payload)
    time.sleep(0.5)
    print(json.dumps(sent), flush=True)
    os._exit(0)  # the run's nodes may be gone: do not wait on closing sessions
''')


def test_fuzz_on_a_running_lockstep_emulation_changes_nothing(tmp_path):
    over = ["duration_s=120", "network.v2v.delay_ms=130", "network.v2v.jitter_ms=60", "network.v2v.loss=0.1", "seed=2"]
    sc = load_scenario("paper-emu-nonsymmetric", over)
    run_id = unique_run_id("fuzzed")
    report = {}

    def fuzz():
        try:
            _fuzz()
        except Exception as exn:  # noqa: BLE001 - reported by the assertion below
            report["out"] = f"fuzzer thread: {type(exn).__name__}: {exn}"

    # the fuzzer draws its examples before the run starts: on a fast machine the lockstep run
    # is over in seconds, sooner than Hypothesis draws 300 examples
    fuzzer = subprocess.Popen([sys.executable, "-c", FUZZER, run_id, str(sc.n_vehicles), "300", "30"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              cwd=tmp_path)
    drawn = fuzzer.stdout.readline().strip()
    assert drawn == "drawn", fuzzer.communicate()[1][-1500:]

    def _fuzz():
        try:
            names = ["plant", *(f"agent/{i}" for i in range(sc.n_vehicles))]
            for name in names:  # every node's endpoint, from its command line
                wait_for_node(run_id, name)
            found = nodes(run_id)
            out, err = fuzzer.communicate(" ".join(endpoint(found[n][1]) for n in names) + "\n", timeout=300)
        finally:
            fuzzer.kill()
        report["out"] = out.strip().splitlines()[-1] if out.strip() else err[-1500:]

    t = threading.Thread(target=fuzz)
    t.start()
    out = tmp_path / "run.mcap"
    s = emulate(sc, clock="lockstep", out=out, run_id=run_id, timeout=60, keys=False)
    t.join()
    assert s.reason == "completed"
    assert report["out"].startswith("{"), report["out"]
    sent = json.loads(report["out"])
    assert sent.get("bytes", 0) + sent.get("json", 0) > 50 and sent.get("replay", 0) > 20, sent
    assert {"nan", "inf", "another run", "wrong sender", "wrong vehicle"} <= set(sent), sent
    same_run(run_log("paper-emu-nonsymmetric", *over), out)
    rejected = {}
    for lm in read_log(out):
        if isinstance(lm.msg, Bye):
            for reason, count in lm.msg.rejected.items():
                rejected[reason] = rejected.get(reason, 0) + count
    assert {"not JSON", "does not match its schema", "a number that is not finite", "sender does not own the topic",
            "vehicle does not match the topic", "old sequence number"} <= set(rejected), rejected
    assert any(isinstance(lm.msg, Diagnostics) for lm in read_log(out))
    from coopcruise.tools.metrics import compute_metrics
    from coopcruise.tools.runlog import load_run

    m = compute_metrics(load_run(out))  # the bad traffic the nodes reported last, in `coopcruise metrics`
    last = {}
    for lm in read_log(out):
        if isinstance(lm.msg, (Bye, Diagnostics)):
            last[lm.msg.header.sender] = lm.msg.rejected
    assert m["messages_rejected"] == sum(c for r in last.values() for k, c in r.items() if not k.startswith("stale")) > 0
    assert m["messages_denied"] == 0

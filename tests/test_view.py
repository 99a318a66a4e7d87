"""`coopcruise view`: runs served to Foxglove over its WebSocket protocol. A client made of
the `websockets` package reads what Foxglove reads: the server info, the advertised
channels (topic, encoding, schema) and the binary message data of a subscription."""

import asyncio
import json
import re
import socket
import struct
import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import pytest
import websockets
import zenoh

from coopcruise.bus.wire import topics
from coopcruise.bus.engine.clock import stopwatch
from coopcruise.bus.run import run_meta
from coopcruise.bus.wire.messages import Bye, Command, Header, NetEvent, PlantState, RunEnd
from coopcruise.bus.log.recorder import McapRecorder, read_log
from coopcruise.bus.zenoh.bus import ZenohBus, ZenohEndpoints, free_ports, zenoh_config
from coopcruise.scenarios.load import load_scenario
from coopcruise.tools.runlog import read_run
from coopcruise.tools.simulate import simulate
from coopcruise.tools.view import (AFTER_BYE_S, FoxgloveView, ViewError, channel_topic, layout, log_topics, play,
                                   port_free, serve_live, serve_log)


ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "layouts" / "foxglove.json"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the SDK's, and older servers'
MESSAGE_DATA = 0x01
# every link delays (and the sensor link drops a few): the log has every network topic
LOSSY = ["network.sensor.delay_ms=20", "network.sensor.loss=0.1", "network.actuation.delay_ms=10",
         "network.v2v.delay_ms=40", "network.v2v.jitter_ms=10"]


def _simulated(tmp_path, overrides) -> Path:
    path = tmp_path / "run.mcap"
    with McapRecorder.to_path(path) as rec:
        simulate(load_scenario("paper-emu-nonsymmetric", overrides), rec.write)
    return path


def cli(*args):
    return subprocess.run([sys.executable, "-m", "coopcruise.tools.cli", *args], capture_output=True, text=True)


class Client:
    """As much of a Foxglove WebSocket client as the tests need: it keeps the server info,
    the advertised channels by topic and every message-data frame as (subscription id,
    timestamp ns, payload)."""

    def __init__(self, ws):
        self.ws = ws
        self.info: dict | None = None
        self.channels: dict[str, dict] = {}
        self.frames: list[tuple[int, int, bytes]] = []

    @classmethod
    async def open(cls, port: int) -> "Client":
        """Connected, with the server's info (its first message) read."""
        c = cls(await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None))
        await c.until(lambda: c.info is not None, timeout=10)
        return c

    async def read(self, timeout: float) -> bool:
        """One message from the server (False when none came within `timeout`)."""
        try:
            m = await asyncio.wait_for(self.ws.recv(), timeout)
        except asyncio.TimeoutError:
            return False
        if isinstance(m, bytes):
            assert m[0] == MESSAGE_DATA, m[:1]
            sub, ts = struct.unpack_from("<IQ", m, 1)
            self.frames.append((sub, ts, m[13:]))
        else:
            j = json.loads(m)
            if j["op"] == "serverInfo":
                self.info = j
            elif j["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in j["channels"]})
        return True

    async def until(self, done, timeout: float = 20.0, tick=None, every: float = 0.02) -> None:
        """Read until `done()`; `tick()` runs whenever `every` s pass with nothing read."""
        t0 = stopwatch()
        while not done():
            assert stopwatch() - t0 < timeout, "timed out"
            if not await self.read(every if tick else 0.5) and tick:
                tick()

    async def subscribe(self, topic: str, sub_id: int) -> None:
        await self.ws.send(json.dumps({"op": "subscribe",
                                       "subscriptions": [{"id": sub_id, "channelId": self.channels[topic]["id"]}]}))

    def payloads(self, sub_id: int) -> list[tuple[int, bytes]]:
        return [(ts, p) for s, ts, p in self.frames if s == sub_id]


def _states_of(client: Client, sub_id: int) -> list[tuple[int, PlantState]]:
    return [(ts, PlantState.model_validate_json(p)) for ts, p in client.payloads(sub_id)]


def test_a_log_is_served_channel_by_channel_with_its_schemas_and_times(tmp_path):
    log = _simulated(tmp_path, ["duration_s=2", *LOSSY])
    msgs, meta, _ = read_run(log)
    want = [lm for lm in msgs if lm.topic == topics.state(meta.header.run_id, 1)]
    stop = threading.Event()

    async def watch(port):
        c = await Client.open(port)
        async with c.ws:
            assert c.ws.subprotocol in SUBPROTOCOLS
            await c.until(lambda: "/plant/1/state" in c.channels)
            await c.subscribe("/plant/1/state", 7)
            await c.until(lambda: len(c.payloads(7)) >= len(want))
            await c.read(0.2)  # nothing more may come on it
        return c

    with FoxgloveView(0, topics=log_topics(msgs)) as view:
        port = view.port
        server = threading.Thread(target=serve_log, args=(view, msgs, 50.0, False, stop, lambda line: None))
        server.start()
        try:
            c = asyncio.run(watch(port))
        finally:
            stop.set()
            server.join(10)
    assert not server.is_alive() and port_free(port)  # the server stopped, the port is free again
    assert c.info["op"] == "serverInfo" and c.info["name"] == "coopcruise"
    # every logged topic is a channel, without the coopcruise/<run id> prefix
    assert set(c.channels) == {channel_topic(lm.topic) for lm in msgs}
    assert {"/plant/0/state", "/vehicle/3/plan", "/net/plant/events", "/run/meta"} <= set(c.channels)
    ch = c.channels["/plant/1/state"]
    assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == ("json", "jsonschema", "coopcruise.PlantState")
    assert json.loads(ch["schema"]) == PlantState.model_json_schema()
    got = _states_of(c, 7)
    assert len(got) == len(want) == 21
    assert all(s.vehicle == 1 and s.header.run_id == meta.header.run_id for _, s in got)
    assert [ts for ts, _ in got] == [lm.log_time_ns for lm in want]  # the log time, in ns
    assert [s for _, s in got] == [lm.msg for lm in want]


def test_playback_keeps_the_recorded_pace_scaled_by_speed(tmp_path):
    msgs = list(read_log(_simulated(tmp_path, ["duration_s=1"])))
    span_s = (msgs[-1].log_time_ns - msgs[0].log_time_ns) / 1e9
    with FoxgloveView(0) as view:
        t0 = stopwatch()
        assert play(view, msgs, speed=4.0) == len(msgs) == view.logged
        took = stopwatch() - t0
        stop = threading.Event()
        stop.set()
        assert play(view, msgs, speed=4.0, stop=stop) == 0  # a stopped playback sends nothing more
    assert span_s == pytest.approx(1.0) and took >= span_s / 4.0  # no message went out before its time


def _header(run, sender, seq, t):
    return Header(run_id=run, sender=sender, seq=seq, step=seq, t=t)


def _net_event(run, receiver, seq):
    return NetEvent(header=_header(run, f"{receiver}/net", seq, 0.1 * seq), topic=topics.plan(run, 0),
                    msg_sender="agent/0", msg_seq=seq, receiver=receiver, link="v2v", delay_ms=40.0, dropped=False)


@pytest.mark.zenoh
def test_a_live_run_on_zenoh_reaches_the_client_and_the_view_ends_with_the_run():
    """An in-process Zenoh publisher on loopback (explicit endpoints, scouting off) plays a
    run's nodes: run/meta advertises the per-vehicle channels, vehicle 1's states come
    through with their send times, another run's never, and the coordinator's bye ends it."""
    run, other = "viewlive01", "viewlive02"
    zport = free_ports(1)[0]
    stop = threading.Event()
    ended: list[int] = []
    meta = run_meta(load_scenario("paper-emu-nonsymmetric"), run, "emulate", "realtime", ["plant"])
    seq = [0]

    with FoxgloveView(0) as view:
        port = view.port
        server = threading.Thread(target=lambda: ended.append(serve_live(
            view, run, ZenohEndpoints(listen=(f"tcp/127.0.0.1:{zport}",), gossip=False), stop, log=lambda line: None)))
        server.start()
        session = zenoh.open(zenoh_config(ZenohEndpoints(connect=(f"tcp/127.0.0.1:{zport}",), gossip=False)))
        try:
            bus = ZenohBus(session, stopwatch)

            def publish_meta():
                bus.publish(topics.meta(run), meta)

            def publish_states():
                # a subscription this new may miss a put: keep sending until they arrive
                k = seq[0]
                seq[0] += 1
                for r in (run, other):
                    bus.publish(topics.state(r, 1), PlantState(header=_header(r, "plant", k, 0.1 * k), vehicle=1,
                                                               x=(0.5, -0.1), u_applied=0.0, speed=25.0, gap=20.0))
                # lockstep: agent 1's network events ride on its command; one claiming to
                # be agent 2's is not agent 1's to carry
                bus.publish(topics.command(run, 1), Command(header=_header(run, "agent/1", k, 0.1 * k), vehicle=1,
                                                            u=0.0),
                            riders=[(topics.net_events(run, a), _net_event(run, a, k)) for a in ("agent/1", "agent/2")])

            async def watch():
                c = await Client.open(port)
                async with c.ws:
                    assert c.ws.subprotocol in SUBPROTOCOLS
                    # no state sent yet: these channels come from run/meta
                    await c.until(lambda: {"/plant/1/state", "/vehicle/3/plan", "/net/agent/2/events"} <= set(c.channels),
                                  tick=publish_meta)
                    await c.subscribe("/plant/1/state", 3)
                    await c.subscribe("/net/agent/1/events", 4)
                    await c.subscribe("/net/agent/2/events", 5)
                    await c.until(lambda: len(c.payloads(3)) >= 5 and len(c.payloads(4)) >= 5, tick=publish_states)
                    bus.publish(topics.end(run), RunEnd(header=_header(run, "plant", 0, 9.0), reason="completed", steps=90))
                    bus.publish(topics.bye(run, topics.COORDINATOR),
                                Bye(header=_header(run, topics.COORDINATOR, 0, 9.1), sent={}, reason="done"))
                    await asyncio.to_thread(server.join, AFTER_BYE_S + 10)
                return c

            c = asyncio.run(watch())
        finally:
            session.close()
            stop.set()
            server.join(10)
    assert ended == [0] and port_free(port)  # it ended by itself, with the run
    got = _states_of(c, 3)
    assert len(got) >= 5 and all(s.vehicle == 1 and s.header.run_id == run for _, s in got)
    assert all(ts == round(s.header.t * 1e9) for ts, s in got)  # the message's own time
    assert [s.header.seq for _, s in got] == sorted({s.header.seq for _, s in got})
    events = [(ts, NetEvent.model_validate_json(p)) for ts, p in c.payloads(4)]
    assert all(e.receiver == "agent/1" and ts == round(e.header.t * 1e9) for ts, e in events)
    assert c.payloads(5) == []


@pytest.mark.procs
def test_a_taken_port_is_one_line_and_exit_2(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert not port_free(port)
        with pytest.raises(ViewError, match=f"port {port} is in use"):
            FoxgloveView(port)
        log = _simulated(tmp_path, ["duration_s=0.5"])
        for args in (["view", str(log), "--port", str(port)],
                     ["emulate", "paper-emu-nonsymmetric", "--view-port", str(port)]):
            r = cli(*args)
            assert r.returncode == 2 and r.stdout == "", (args, r.stdout, r.stderr)
            assert len(r.stderr.strip().splitlines()) == 1 and "in use" in r.stderr, r.stderr


@pytest.mark.procs
def test_the_command_plays_a_log_and_exits_when_done(tmp_path):
    log = _simulated(tmp_path, ["duration_s=1"])
    want = [lm.msg for lm in read_log(log) if lm.topic.endswith("/plant/1/state")]
    p = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "view", str(log), "--port", "0",
                          "--speed", "20", "--exit-when-done"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stdout.readline()
        m = re.match(r"view: ws://localhost:(\d+) ", line)
        assert m, (line, p.stderr.read() if p.poll() is not None else "")

        async def watch():
            c = await Client.open(int(m[1]))
            async with c.ws:
                await c.until(lambda: "/plant/1/state" in c.channels)
                await c.subscribe("/plant/1/state", 1)
                try:
                    while await c.read(10):
                        pass
                except websockets.ConnectionClosed:  # the server is gone: it played everything
                    pass
            return c

        c = asyncio.run(watch())
        assert p.wait(20) == 0
        assert p.stdout.read().startswith("view: played ")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        p.stdout.close()
        p.stderr.close()
    assert [s for _, s in _states_of(c, 1)] == want


@pytest.mark.procs
@pytest.mark.slow
def test_emulate_with_view_serves_the_run_live(tmp_path):
    """`emulate --view-port P`: a live view beside the nodes; the client gets vehicle 1's
    states exactly as the recorder logged them, and --json output stays JSON."""
    port = free_ports(1)[0]
    out = tmp_path / "emu.mcap"
    p = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "emulate", "paper-emu-nonsymmetric",
                          "--set", "duration_s=2", "--view-port", str(port), "--out", str(out), "--quiet", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()  # printed once the port is checked, before any node starts
        assert line.startswith(f"view: ws://localhost:{port} "), line

        async def watch():
            t0 = stopwatch()
            while True:  # the view process is starting: connect once it listens
                try:
                    c = await Client.open(port)
                    break
                except OSError:
                    assert stopwatch() - t0 < 30 and p.poll() is None, "the view never listened"
                    await asyncio.sleep(0.05)
            async with c.ws:
                await c.until(lambda: "/plant/1/state" in c.channels, timeout=60)
                await c.subscribe("/plant/1/state", 2)
                try:
                    while await c.read(30):
                        pass
                except websockets.ConnectionClosed:  # the view ends with the run
                    pass
            return c

        c = asyncio.run(watch())
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, stderr
    assert json.loads(stdout)["clock"] == "realtime"  # the view's line went to stderr
    logged = [lm.msg for lm in read_log(out) if lm.topic.endswith("/plant/1/state")]
    assert len(logged) == 21 and [s for _, s in _states_of(c, 2)] == logged


# -- the layout --------------------------------------------------------------------------

PATH = re.compile(r"^(?P<topic>/[^.{\[]+)(?P<fields>(?:\.[A-Za-z_]\w*(?:\[\d+\])*)+)$")


def _split_path(path: str) -> tuple[str, list]:
    """A plain Foxglove message path: `/plant/0/state.x[0]` -> ("/plant/0/state", ["x", 0])."""
    m = PATH.match(path)
    assert m, f"{path}: not a plain message path"
    steps: list = []
    for name, idx in re.findall(r"\.([A-Za-z_]\w*)((?:\[\d+\])*)", m["fields"]):
        steps += [name, *(int(k) for k in re.findall(r"\[(\d+)\]", idx))]
    return m["topic"], steps


def _leaves(node) -> list[str]:
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def test_the_shipped_layout_is_the_generated_one_and_well_formed():
    lay = json.loads(LAYOUT.read_text())
    assert lay == layout(4)  # edit tools/view.py, then `coopcruise view --layout 4 > layouts/foxglove.json`
    assert set(lay) >= {"configById", "layout", "globalVariables", "userNodes"}
    panels = lay["configById"]
    assert sorted(_leaves(lay["layout"])) == sorted(panels) and len(panels) == 6
    for pid, cfg in panels.items():
        assert pid.startswith("Plot!") and cfg["xAxisVal"] == "timestamp" and cfg["paths"]
        assert all(p["enabled"] and p["timestampMethod"] == "receiveTime" for p in cfg["paths"])


def test_every_path_the_layout_plots_is_in_a_real_run_for_every_vehicle(tmp_path):
    lay = json.loads(LAYOUT.read_text())
    log = _simulated(tmp_path, ["duration_s=2", *LOSSY])
    by_topic = defaultdict(list)
    for lm in read_log(log):
        by_topic[channel_topic(lm.topic)].append(lm.msg.model_dump(mode="json"))
    titles = set()
    for cfg in lay["configById"].values():
        titles.add(cfg["foxglovePanelTitle"])
        vehicles = set()
        for series in cfg["paths"]:
            topic, steps = _split_path(series["value"])
            assert topic in by_topic, f"{series['value']}: no {topic} in the log"
            values = []
            for d in by_topic[topic]:
                for s in steps:
                    d = d[s]  # KeyError / IndexError: a field the messages do not have
                values.append(d)
            assert any(isinstance(v, float) for v in values), f"{series['value']}: nothing to plot"
            assert all(v is None or isinstance(v, (int, float)) for v in values), series["value"]
            vehicles |= {int(v) for v in re.findall(r"/(\d+)/", topic)}
        assert vehicles == {0, 1, 2, 3}, (cfg["foxglovePanelTitle"], vehicles)
    paths = {p["value"] for cfg in lay["configById"].values() for p in cfg["paths"]}
    for i in range(4):  # the paper's plots, each vehicle
        assert {f"/plant/{i}/state.x[0]", f"/plant/{i}/state.speed", f"/vehicle/{i}/plan.beta",
                f"/vehicle/{i}/plan.psi", f"/vehicle/{i}/command.u", f"/net/agent/{i}/events.delay_ms"} <= paths
    assert "/net/plant/events.delay_ms" in paths and len(titles) == 6


@pytest.mark.procs
def test_the_layout_for_another_platoon_size_is_printed():
    r = cli("view", "--layout", "7")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == layout(7) and "/vehicle/6/plan.beta" in r.stdout
    r = cli("view", "--layout", "7", "x.mcap")
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1


@pytest.mark.procs
def test_a_live_view_told_the_vehicles_has_their_channels_before_the_run_starts(tmp_path):
    """`view --run-id R --vehicles N` (how emulate starts it): every vehicle's channels are
    in a client's first advertise, with no run on the bus yet (a channel made while a
    client connects may refuse its subscription); 0 vehicles is one line, exit 2."""
    port, zport = free_ports(2)
    p = subprocess.Popen([sys.executable, "-m", "coopcruise.tools.cli", "view", "--run-id", "nothere", "--vehicles", "3",
                          "--port", str(port), "--listen", f"tcp/127.0.0.1:{zport}"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert p.stdout.readline().startswith(f"view: ws://localhost:{port} ")

        async def first_advertise():
            c = await Client.open(port)
            async with c.ws:
                await c.until(lambda: bool(c.channels), timeout=10)
            return set(c.channels)

        got = asyncio.run(first_advertise())
    finally:
        p.terminate()
        p.communicate(timeout=30)
    want = {"/plant/tick", "/run/end", "/net/plant/events",
            *(f"/{kind}" for i in range(3) for kind in (f"plant/{i}/state", f"vehicle/{i}/command", f"vehicle/{i}/plan",
                                                        f"net/agent/{i}/events"))}
    assert want <= got and "/plant/3/state" not in got
    r = cli("view", "--run-id", "nothere", "--vehicles", "0", "--listen", f"tcp/127.0.0.1:{zport}")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--vehicles 0" in r.stderr

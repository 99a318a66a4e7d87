"""`coopcruise view`: a run in Foxglove, served over the Foxglove WebSocket protocol by
foxglove-sdk's server.

Every coopcruise topic becomes one channel: JSON messages, the JSON schema of the topic's
pydantic model (the schema the MCAP recorder writes), named `coopcruise.<Model>`. Channel
topics drop the `coopcruise/<run_id>` prefix (`coopcruise/ab12/plant/0/state` is
`/plant/0/state`), so one layout (`layout()`, shipped as `layouts/foxglove.json`)
works for every run. A message's timestamp is its time in the run, in ns: the log time
when played from a log, the header's send time when live.

* From a log (`serve_log`): every channel is advertised at once; playback starts once a
  client subscribes (a client that connects later would have missed the start) and keeps
  the recorded pace, `speed` times faster. The server then stays up until Ctrl-C.
* Live (`serve_live`): a Zenoh subscriber to `coopcruise/<run_id>/**` forwards each
  message as it comes (the callback only enqueues); run/meta advertises the run's
  per-vehicle channels before the first step. It ends a moment after the coordinator's
  bye (or a few seconds after run/end if that bye never comes), or on Ctrl-C / SIGTERM.

The server drops a slow client's oldest messages once `BACKLOG` are queued for it: a
viewer may lose data, the log never does.
"""

from __future__ import annotations

import json
import socket
import threading
from typing import Iterable

import foxglove
from foxglove.websocket import ServerListener
from pydantic import BaseModel

from ..bus.zenoh.access import OBSERVER
from ..bus.wire import topics
from ..bus.engine.clock import RunClock, sleep, stopwatch
from ..bus.wire.messages import Bye, RunEnd, RunMeta
from ..bus.zenoh.bus import ZenohBus, ZenohEndpoints, open_session

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
BACKLOG = 16384  # messages queued per client before the server drops its oldest
START_GRACE_S = 0.3  # after the first subscription, for a client's other subscriptions to land
AFTER_BYE_S = 1.0  # live: what the other nodes still send after the coordinator's bye
AFTER_END_S = 5.0  # live: give up waiting for the coordinator's bye this long after run/end
DRAIN_S = 0.5  # log, --exit-when-done: served after the last message, for the clients' queues to empty
CLOSE_S = 2.0  # how long close() waits for the port to be free
LAYOUT_VEHICLES = 4  # the presets' platoon: layouts/foxglove.json is layout(4)


class ViewError(RuntimeError):
    """The view cannot serve (its port is taken); the message is one line."""


def channel_topic(topic: str) -> str:
    """The Foxglove channel of a coopcruise topic: `coopcruise/<run_id>/plant/0/state`
    -> `/plant/0/state`."""
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != topics.PREFIX or not parts[1] or not parts[2]:
        raise KeyError(topic)
    return "/" + parts[2]


def json_schema(model: type[BaseModel]) -> bytes:
    """The channel schema of a model: its pydantic JSON schema, as the recorder writes it."""
    return json.dumps(model.model_json_schema()).encode()


def port_free(port: int, host: str = DEFAULT_HOST) -> bool:
    """Nothing listens on host:port (bound as the server binds, with SO_REUSEADDR, so a
    closed connection's TIME_WAIT does not count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def connect_line(port: int, then: str = "") -> str:
    """The one line saying where to connect."""
    return (f"view: ws://localhost:{port} (Foxglove: Open connection > Foxglove WebSocket; "
            f"layout: layouts/foxglove.json){then}")


class _Subscribed(ServerListener):
    """Sets `first` when any client subscribes to any channel (the SDK calls it on its own
    thread; an Event is all it touches)."""

    def __init__(self) -> None:
        self.first = threading.Event()

    def on_subscribe(self, client, channel) -> None:
        self.first.set()


class FoxgloveView:
    """A foxglove-sdk WebSocket server on a context of its own, with one JSON channel per
    coopcruise topic: those of `topics` before the server starts (a client then finds them
    all in its first advertise: the SDK 0.30 may refuse a subscription to a channel created
    while that client connects), any other on first use. Closing it stops the server and
    frees the port."""

    def __init__(self, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, name: str = "coopcruise",
                 topics: Iterable[str] = ()):
        self.context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        for topic in topics:
            self.channel(topic)
        self.listener = _Subscribed()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context,
                                                server_listener=self.listener, message_backlog_size=BACKLOG)
        except RuntimeError as exn:  # the SDK's FoxgloveError: "Failed to bind port: Address already in use"
            if "in use" in str(exn) or "bind" in str(exn).lower():
                raise ViewError(f"view: port {port} is in use ({host}:{port})") from exn
            raise
        self._host = host
        self.logged = 0

    @property
    def port(self) -> int:
        return self.server.port

    def channel(self, topic: str) -> foxglove.Channel:
        """The channel of a coopcruise topic (KeyError for a topic coopcruise does not know)."""
        ch = self._channels.get(topic)
        if ch is None:
            model = topics.model_for(topic)
            schema = foxglove.Schema(name=topics.schema_name(model), encoding="jsonschema", data=json_schema(model))
            ch = foxglove.Channel(channel_topic(topic), schema=schema, message_encoding="json", context=self.context)
            self._channels[topic] = ch
        return ch

    def log(self, topic: str, payload: bytes, time_ns: int) -> None:
        """One message (its JSON, as it crossed the bus) at `time_ns` into the run."""
        self.channel(topic).log(payload, log_time=max(0, int(time_ns)))
        self.logged += 1

    def close(self) -> None:
        """Stop the server; returns once its port is free (the SDK's `stop` returns before
        its listener is gone, within a millisecond or so; at most CLOSE_S is waited)."""
        port = self.port
        self.server.stop()  # it unadvertises every channel; the channels go with the context
        t0 = stopwatch()
        while not port_free(port, self._host) and stopwatch() - t0 < CLOSE_S:
            sleep(0.005)

    def __enter__(self) -> "FoxgloveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def play(view: FoxgloveView, messages: list, speed: float = 1.0, stop: threading.Event | None = None) -> int:
    """Log `messages` (LoggedMessage, in log-time order) at their recorded pace, `speed`
    times faster: message k goes out `(t_k - t_0) / speed` s after the first. Returns how
    many went out (fewer when `stop` is set)."""
    stop = stop or threading.Event()
    if not messages:
        return 0
    first = messages[0].log_time_ns
    t0 = stopwatch()
    for n, lm in enumerate(messages):
        wait = (lm.log_time_ns - first) / 1e9 / speed - (stopwatch() - t0)
        if (wait > 0 and stop.wait(wait)) or stop.is_set():
            return n
        view.log(lm.topic, lm.msg.model_dump_json().encode(), lm.log_time_ns)
    return len(messages)


def serve_log(view: FoxgloveView, messages: list, speed: float = 1.0, exit_when_done: bool = False,
              stop: threading.Event | None = None, log=print) -> int:
    """Wait for a client's subscription, play the log, then serve until `stop` (Ctrl-C)
    unless `exit_when_done`. Make the view with the log's topics (`log_topics`)."""
    stop = stop or threading.Event()
    for lm in messages:  # any the view was not made with
        view.channel(lm.topic)
    while not view.listener.first.wait(0.2):
        if stop.is_set():
            return 0
    if stop.wait(START_GRACE_S):
        return 0
    n = play(view, messages, speed, stop)
    if n == len(messages):
        log(f"view: played {n} messages" + ("" if exit_when_done else "; serving until Ctrl-C"))
    if exit_when_done:
        stop.wait(DRAIN_S)  # the SDK has no flush: what is queued for a client goes out before it stops
    while not exit_when_done and not stop.wait(0.5):
        pass
    return 0


def log_topics(messages: list) -> list[str]:
    """A log's topics, each once, in order of first message."""
    return list(dict.fromkeys(lm.topic for lm in messages))


def run_channels(run_id: str, n: int) -> list[str]:
    """The topics every run of n vehicles has: the tick, the end, and each vehicle's; and
    the network events the layout plots (a run on a non-ideal network has them)."""
    return [topics.tick(run_id), topics.end(run_id),
            *(f(run_id, i) for i in range(n) for f in (topics.state, topics.command, topics.plan)),
            *(topics.net_events(run_id, topics.agent(i)) for i in range(n)), topics.net_events(run_id, topics.PLANT)]


def advertise_run(view: FoxgloveView, run_id: str, meta: RunMeta) -> None:
    """The channels every run has, per vehicle: advertised at run/meta (if they were not
    at the start), so a client subscribes before the first step instead of after it."""
    for topic in run_channels(run_id, len(meta.scenario.get("vehicles", []))):
        view.channel(topic)


def serve_live(view: FoxgloveView, run_id: str, endpoints: ZenohEndpoints, stop: threading.Event | None = None,
               log=print) -> int:
    """Forward every message of run `run_id` from Zenoh to the view until the run is over
    (see the module docstring) or `stop` is set."""
    stop = stop or threading.Event()
    with open_session(endpoints, OBSERVER) as session:
        bus = ZenohBus(session, RunClock().now)
        bus.subscribe(topics.everything(run_id))
        deadline = None  # stopwatch reading at which the view ends
        try:
            while not stop.is_set() and (deadline is None or stopwatch() < deadline):
                got = bus.receive(timeout=0.1)
                if got is None:  # nothing, or not a coopcruise message: nothing to plot
                    continue
                raw, msg = got
                if isinstance(msg, RunMeta):
                    advertise_run(view, run_id, msg)
                for r, m in [(raw, msg), *bus.riders(raw)]:  # lockstep: network events ride on commands
                    view.log(r.topic, r.payload, round(m.header.t * 1e9))
                if isinstance(msg, RunEnd) and deadline is None:
                    deadline = stopwatch() + AFTER_END_S
                elif isinstance(msg, Bye) and msg.header.sender == topics.COORDINATOR:
                    deadline = min(deadline or float("inf"), stopwatch() + AFTER_BYE_S)
        finally:
            bus.close()
    if not stop.is_set():
        log(f"view: run {run_id} is over ({view.logged} messages)")
    return 0


# -- the layout --------------------------------------------------------------------------

_PANELS = [  # id, title, y label, series (message path, label) for vehicle i
    ("position", "Position deviation s_i", "m", lambda i: (f"/plant/{i}/state.x[0]", f"vehicle {i}")),
    ("speed", "Speed", "m/s", lambda i: (f"/plant/{i}/state.speed", f"vehicle {i}")),
    ("beta", "Disagreement point beta_i", "", lambda i: (f"/vehicle/{i}/plan.beta", f"vehicle {i}")),
    ("psi", "Local cost psi_i", "", lambda i: (f"/vehicle/{i}/plan.psi", f"vehicle {i}")),
    ("input", "Input u_i", "", lambda i: (f"/vehicle/{i}/command.u", f"vehicle {i}")),
    ("delay", "Applied delay (received by)", "ms", lambda i: (f"/net/agent/{i}/events.delay_ms", f"agent {i}")),
]
_EXTRA = {"delay": [("/net/plant/events.delay_ms", "plant (actuation)")]}


def _plot(title: str, y_label: str, series: list[tuple[str, str]]) -> dict:
    return {
        "paths": [{"value": path, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
                  for path, label in series],
        "foxglovePanelTitle": title,
        "yAxisLabel": y_label,
        "xAxisVal": "timestamp",
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": False,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": True,
    }


def layout(n_vehicles: int = LAYOUT_VEHICLES) -> dict:
    """The paper's plots as Foxglove Plot panels, three rows of two, for vehicles
    0..n-1, in the format of Foxglove's layout export (what "Import from file..." reads):
    `configById` (panel id -> config) and `layout` (a tree of row / column splits).
    Series use message-path syntax on the view's channel topics, e.g. `/plant/0/state.x[0]`."""
    config = {}
    for key, title, y_label, series in _PANELS:
        config[f"Plot!{key}"] = _plot(title, y_label, [series(i) for i in range(n_vehicles)] + _EXTRA.get(key, []))
    ids = list(config)

    def split(a, b, direction: str, pct: float) -> dict:
        return {"first": a, "second": b, "direction": direction, "splitPercentage": pct}

    rows = [split(ids[k], ids[k + 1], "row", 50) for k in range(0, len(ids), 2)]
    tree = split(rows[0], split(rows[1], rows[2], "column", 50), "column", 100 / 3)
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": tree}


def layout_json(n_vehicles: int = LAYOUT_VEHICLES) -> str:
    return json.dumps(layout(n_vehicles), indent=2) + "\n"

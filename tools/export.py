"""`coopcruise export`: a run's log as four tables, CSV or Parquet, one row per message.

* `states` (one per `PlantState`): step, t, vehicle, s, v, speed, gap, u_applied
* `commands` (one per `Command`): step, t, vehicle, u, sender, seq
* `plans` (one per `Plan`): step, t, vehicle, u0, psi, beta, status, certificate,
  kkt_residual, solve_ms, controller, cost_scale, plan_u (Np inputs), plan_x (Np states
  `[s, v]`)
* `network` (one per `NetEvent`): step, t, topic, sender, seq, receiver, link, delay_ms,
  dropped; `topic`, `sender` and `seq` name the message the event is about, `t` is when
  it reached the receiver (before its delay)

`t` is the header's send time (s since the run start). Missing values (vehicle 0's gap, a
dropped message's delay, the beta of a controller without one) are empty in CSV and null
in Parquet; plan_u and plan_x are JSON arrays in CSV and list columns in Parquet. Floats
are written with as many digits as it takes to read them back exactly.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..bus.wire.messages import Command, Plan, PlantState
from .rundata import net_events

FORMATS = ("csv", "parquet")

_F, _I, _S, _B = pa.float64(), pa.int64(), pa.string(), pa.bool_()
SCHEMAS = {
    "states": pa.schema([("step", _I), ("t", _F), ("vehicle", _I), ("s", _F), ("v", _F), ("speed", _F),
                         ("gap", _F), ("u_applied", _F)]),
    "commands": pa.schema([("step", _I), ("t", _F), ("vehicle", _I), ("u", _F), ("sender", _S), ("seq", _I)]),
    "plans": pa.schema([("step", _I), ("t", _F), ("vehicle", _I), ("u0", _F), ("psi", _F), ("beta", _F),
                        ("status", _S), ("certificate", _S), ("kkt_residual", _F), ("solve_ms", _F),
                        ("controller", _S), ("cost_scale", _F), ("plan_u", pa.list_(_F)),
                        ("plan_x", pa.list_(pa.list_(_F)))]),
    "network": pa.schema([("step", _I), ("t", _F), ("topic", _S), ("sender", _S), ("seq", _I), ("receiver", _S),
                          ("link", _S), ("delay_ms", _F), ("dropped", _B)]),
}
TABLES = tuple(SCHEMAS)


@dataclass(frozen=True)
class Table:
    """One table: its columns (named as in `SCHEMAS[name]`), each a list of one value per
    row; None where a value is missing."""

    name: str
    columns: dict[str, list]

    def __len__(self) -> int:
        return len(next(iter(self.columns.values())))

    def rows(self):
        return zip(*self.columns.values())


def _table(name: str, rows: list[tuple]) -> Table:
    names = SCHEMAS[name].names
    cols = list(zip(*rows)) if rows else [()] * len(names)
    return Table(name, {n: list(c) for n, c in zip(names, cols)})


def tables(msgs: list) -> dict[str, Table]:
    """The four tables of a run from its logged messages (in log order)."""
    states, commands, plans = [], [], []
    for lm in msgs:
        m = lm.msg
        if isinstance(m, PlantState):
            h = m.header
            states.append((h.step, h.t, m.vehicle, m.x[0], m.x[1], m.speed, m.gap, m.u_applied))
        elif isinstance(m, Command):
            h = m.header
            commands.append((h.step, h.t, m.vehicle, m.u, h.sender, h.seq))
        elif isinstance(m, Plan):
            h = m.header
            plans.append((h.step, h.t, m.vehicle, m.plan_u[0], m.psi, m.beta, m.status, m.certificate,
                          m.kkt_residual, m.solve_ms, m.controller, m.cost_scale, list(m.plan_u),
                          [list(x) for x in m.plan_x]))
    net = net_events(msgs)  # the one reading of NetEvents, shared with RunData.net
    delay = [None if np.isnan(d) else d for d in net.delay_ms.tolist()]
    network = list(zip(net.step.tolist(), net.t.tolist(), net.topic.tolist(), net.sender.tolist(), net.seq.tolist(),
                       net.receiver.tolist(), net.link.tolist(), delay, net.dropped.tolist()))
    return {"states": _table("states", states), "commands": _table("commands", commands),
            "plans": _table("plans", plans), "network": _table("network", network)}


def _csv_cell(value):
    if value is None:
        return ""
    if isinstance(value, list):
        return json.dumps(value)
    return value  # str(float) is the shortest repr that reads back exactly


def write_tables(tabs: dict[str, Table], out_dir: str | Path, fmt: str) -> list[Path]:
    """`out_dir/<table>.csv` or `.parquet` for every table (an empty table still gets its
    header or schema); the files written."""
    if fmt not in FORMATS:
        raise ValueError(f"export format {fmt!r}: must be one of {', '.join(FORMATS)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, tab in tabs.items():
        path = out / f"{name}.{fmt}"
        if fmt == "csv":
            with path.open("w", newline="") as f:
                w = csv.writer(f)
                w.writerow(tab.columns)
                w.writerows([_csv_cell(v) for v in row] for row in tab.rows())
        else:
            pq.write_table(pa.Table.from_pydict(tab.columns, schema=SCHEMAS[name]), path)
        written.append(path)
    return written


def default_out_dir(log: str | Path) -> Path:
    """Beside the log: `runs/c.mcap` exports to `runs/c-export/`."""
    p = Path(log)
    return p.with_name(f"{p.stem}-export")

"""The plant node: every vehicle's true dynamics, the clock master (SPEC §5).

A step function over explicit inputs. Its clock policy calls `start()` once and
`end_period()` at `t_{k+1}`, each returning the messages to publish; its driver
(bus.engine.driver) calls `on_message` for every command at its arrival. Inside a period
the plant integrates piecewise: the input in force until a command's arrival instant, the
new one after it (SPEC §1). A vehicle whose command for period k has not arrived by
`t_{k+1}` is late (a deadline miss); it keeps the last input. One whose commands have
stopped for `faults.fallback_after_periods` periods (its controller died) gets the
fallback input: hold the last, coast (zero input), or brake at `faults.brake_decel`; its
state says which. One on the fallback for longer than `faults.uncontrolled_s` has lost its
controller (its tick says so; by default the run ends `uncontrolled`), as a follower whose
gap reaches `faults.collision_gap_m` has collided.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bus.wire import topics
from ..scenarios.instants import step_instant
from ..bus.wire.messages import Command, Header, PlantState, RunEnd, Tick
from ..scenarios.schema import Scenario
from .dynamics import VehicleModel, integrate_period, make_uncertainty

NAME = "plant"


@dataclass(frozen=True)
class _Pending:
    arrival: float
    step: int
    u: float


class PlantNode:
    name = NAME

    def __init__(self, scenario: Scenario, run_id: str):
        self.sc = scenario
        self.run_id = run_id
        self.models = [VehicleModel(v.a1, v.a2, v.b1) for v in scenario.vehicles]
        self.f = [make_uncertainty(v.uncertainty.kind, v.uncertainty.gain) for v in scenario.vehicles]
        self.x = np.array([v.x0 for v in scenario.vehicles], dtype=float)
        n = scenario.n_vehicles
        self.u = np.zeros(n)
        self.u_step = np.full(n, -1)  # step of the command in force
        self.pending: list[list[_Pending]] = [[] for _ in range(n)]
        self.fallback: list[str | None] = [None] * n  # the fallback in force over the last period
        self.lost: list[int] = []  # vehicles whose controller the run went on without
        self.collided: set[int] = set()  # followers that have collided (each is logged once)
        self._first_hit: list[int] = []  # collided at the start, logged on the first tick
        self.fallback_periods = [0] * n  # periods in a row on the fallback, up to the last
        self.uncontrolled: set[int] = set()  # on it longer than faults.uncontrolled_s (logged once)
        self.k = 0
        self.done = False
        self._tick_seq = 0

    def _header(self, seq: int, step: int, t: float) -> Header:
        return Header(run_id=self.run_id, sender=NAME, seq=seq, step=step, t=t)

    def _states(self, t: float) -> list[tuple[str, PlantState]]:
        out = []
        vc, sp = self.sc.cruise_speed, self.sc.spacing_m
        for i in range(self.sc.n_vehicles):
            s, v = self.x[i]
            gap = None if i == 0 else float(self.x[i - 1, 0] - s + sp)
            msg = PlantState(
                header=self._header(self.k, self.k, t), vehicle=i, x=(float(s), float(v)),
                u_applied=float(self.u[i]), speed=float(vc + v), gap=gap, fallback=self.fallback[i],
            )
            out.append((topics.state(self.run_id, i), msg))
        return out

    def start(self) -> list[tuple[str, object]]:
        """The states of step 0; a platoon that starts in a collision (a gap at or below
        faults.collision_gap_m) ends there when the scenario stops at one (no tick: no
        period ran), and has it logged on the first tick otherwise."""
        out: list[tuple[str, object]] = self._states(0.0)
        self._first_hit = self._collisions()
        if self._first_hit and self.sc.faults.on_collision == "stop":
            self.done = True
            end = RunEnd(header=self._header(0, 0, 0.0), reason="collided", steps=0,
                         detail=self._collision_text(self._first_hit, 0.0))
            out.append((topics.end(self.run_id), end))
        return out

    def gaps(self) -> np.ndarray:
        """Every follower's gap to the vehicle ahead (m), vehicle 1 first."""
        return self.x[:-1, 0] - self.x[1:, 0] + self.sc.spacing_m

    def _collisions(self) -> list[int]:
        """The followers whose gap is at or below faults.collision_gap_m now, for the first time."""
        hit = [int(i) + 1 for i in np.nonzero(self.gaps() <= self.sc.faults.collision_gap_m)[0]
               if int(i) + 1 not in self.collided]
        self.collided.update(hit)
        return hit

    def _uncontrolled(self) -> list[int]:
        """The vehicles whose fallback has now lasted longer than faults.uncontrolled_s, for
        the first time since their controller was last heard."""
        limit = self.sc.faults.uncontrolled_s / self.sc.dt
        for i, n in enumerate(self.fallback_periods):
            if n == 0:
                self.uncontrolled.discard(i)  # its controller is back
        new = [i for i, n in enumerate(self.fallback_periods) if n > limit + 1e-9 and i not in self.uncontrolled]
        self.uncontrolled.update(new)
        return new

    def _uncontrolled_text(self, astray: list[int], t: float) -> str:
        f = self.sc.faults
        return "; ".join(f"vehicle {i} on the {self.fallback[i]} fallback for {self.fallback_periods[i] * self.sc.dt:g} s"
                         f" at t={t:g} s (faults.uncontrolled_s = {f.uncontrolled_s:g} s)" for i in astray)

    def _collision_text(self, hit: list[int], t: float) -> str:
        gaps = self.gaps()
        return "; ".join(f"vehicle {i} into vehicle {i - 1} at t={t:g} s (gap {gaps[i - 1]:.3g} m)" for i in hit)

    def on_message(self, topic: str, msg, arrival: float) -> None:
        """A command, in force from its `arrival` (bus.engine.driver's node; the plant asks
        for no step: its period ends on the clock, `end_period`)."""
        if isinstance(msg, Command):
            self.pending[msg.vehicle].append(_Pending(arrival, msg.header.step, msg.u))

    def _fallback_input(self, i: int) -> float:
        f = self.sc.faults
        if f.fallback == "coast":
            return 0.0
        if f.fallback == "brake":  # b1 u = -decel
            return max(-self.sc.u_max, -f.brake_decel / self.models[i].b1)
        return float(self.u[i])

    def rejoin(self, vehicles: list[int]) -> None:
        """Their controllers are back (restarted, lockstep): the run no longer goes on without them."""
        self.lost = [i for i in self.lost if i not in vehicles]

    def end_period(self, lost: tuple[int, ...] = ()) -> list[tuple[str, object]]:
        """Integrate period k over `[t_k, t_{k+1})` and publish the states of step k+1.
        `lost`: vehicles whose controller the shell declared dead in this period (logged on
        the tick; the run goes on without them)."""
        self.lost.extend(lost)
        dt, k = self.sc.dt, self.k
        t0, t1 = step_instant(k, dt), step_instant(k + 1, dt)
        late = []
        diverged = ""
        new_x = self.x.copy()
        for i in range(self.sc.n_vehicles):
            now = sorted(
                (p for p in self.pending[i] if p.arrival < t1 - 1e-12), key=lambda p: (p.arrival, p.step)
            )
            self.pending[i] = [p for p in self.pending[i] if p.arrival >= t1 - 1e-12]
            pieces, cursor = [], t0
            for p in now:
                if p.step <= self.u_step[i]:
                    continue  # an older command overtaken by a newer one
                at = max(p.arrival, t0)
                pieces.append((at - cursor, self.u[i]))
                cursor = at
                self.u[i], self.u_step[i] = p.u, p.step
            if self.u_step[i] < k:
                late.append(i)
            self.fallback[i] = None
            if self.u_step[i] <= k - self.sc.faults.fallback_after_periods:  # its controller is silent
                self.fallback[i] = self.sc.faults.fallback
                self.u[i] = self._fallback_input(i)
                pieces.append((t1 - cursor, self.u[i]))
            else:
                pieces.append((t1 - cursor, self.u[i]))
            self.fallback_periods[i] = self.fallback_periods[i] + 1 if self.fallback[i] else 0
            try:
                new_x[i] = integrate_period(self.models[i], self.x[i], pieces, self.f[i])
            except (ArithmeticError, np.linalg.LinAlgError) as exn:
                diverged = f"vehicle {i}: {exn}"
        self.k += 1
        out: list[tuple[str, object]] = [
            (topics.tick(self.run_id), Tick(header=self._header(self._tick_seq, k, t1), late=late, lost=list(lost)))
        ]
        self._tick_seq += 1
        if not diverged and not (
            np.all(np.isfinite(new_x)) and np.max(np.abs(new_x)) <= self.sc.divergence_bound
        ):
            worst = int(np.argmax(np.max(np.abs(np.nan_to_num(new_x, nan=np.inf)), axis=1)))
            diverged = f"vehicle {worst} left |x| <= {self.sc.divergence_bound:g}"
        if diverged:
            self.done = True
            end = RunEnd(header=self._header(0, self.k, t1), reason="diverged", steps=self.k, detail=diverged,
                         lost=list(self.lost))
            return out + [(topics.end(self.run_id), end)]
        self.x = new_x
        out += self._states(t1)
        hit, self._first_hit = self._first_hit + self._collisions(), []
        astray = self._uncontrolled()
        if hit or astray:
            out[0] = (out[0][0], out[0][1].model_copy(update={"collided": hit, "uncontrolled": astray}))
        faults = self.sc.faults
        why = (("collided", self._collision_text(hit, t1)) if hit and faults.on_collision == "stop" else
               ("uncontrolled", self._uncontrolled_text(astray, t1)) if astray and faults.on_uncontrolled == "stop"
               else None)
        if why:
            self.done = True
            end = RunEnd(header=self._header(0, self.k, t1), reason=why[0], steps=self.k, detail=why[1],
                         lost=list(self.lost))
            return out + [(topics.end(self.run_id), end)]
        if self.k >= self.sc.n_steps:
            self.done = True
            end = RunEnd(header=self._header(0, self.k, t1), reason="completed", steps=self.k, lost=list(self.lost))
            out.append((topics.end(self.run_id), end))
        return out

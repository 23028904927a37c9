"""The progress display of a batch of flights: a tqdm bar (rollouts, rate, ETA)
on a terminal, a line per finished batch otherwise (logs, CI), with the
conditions done, the simulated flight-s per wall-s and the compile time.
Used by sweeps (:mod:`harness.experiment.sweep`) and by in-memory runs
(:func:`harness.experiment.runner.run`: ``harness tune``'s flights)."""
from __future__ import annotations

import dataclasses
import sys
import time


@dataclasses.dataclass
class Progress:
    """What the progress display shows, updated once per finished batch."""
    rollouts_total: int
    conditions_total: int
    rollouts_done: int = 0
    conditions_done: int = 0
    flight_s: float = 0.0       # simulated, in batches flown by this invocation
    run_s: float = 0.0          # their execution time (compile excluded)
    compile_s: float = 0.0

    @property
    def flight_s_per_s(self) -> float:
        return self.flight_s / self.run_s if self.run_s > 0 else float("nan")


class Display:
    """tqdm bar on a terminal; a line per batch otherwise, with an ETA from the
    wall time per rollout flown so far by this display (compiles included)."""

    def __init__(self, pr: Progress, name: str, stream=None):
        self.pr, self.name, self.stream = pr, name, stream or sys.stderr
        self.bar = None
        self.t0, self.start_done = time.monotonic(), pr.rollouts_done
        if self.stream.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=pr.rollouts_total, initial=pr.rollouts_done, unit="rollout", desc=name,
                            file=self.stream, dynamic_ncols=True, smoothing=0.0)

    def eta_s(self) -> float:
        """Seconds left at the mean wall time per rollout flown so far (nan before the first batch)."""
        flown = self.pr.rollouts_done - self.start_done
        if flown <= 0:
            return float("nan")
        return (time.monotonic() - self.t0) / flown * (self.pr.rollouts_total - self.pr.rollouts_done)

    def update(self, n_rollouts: int) -> None:
        pr = self.pr
        text = (f"conditions {pr.conditions_done}/{pr.conditions_total}, "
                f"{pr.flight_s_per_s:.3g} flight-s/s, compile {pr.compile_s:.0f} s")
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=False)
            self.bar.update(n_rollouts)
        else:
            eta = self.eta_s()
            left = f", ETA {eta:.0f} s" if pr.rollouts_done < pr.rollouts_total and eta == eta else ""
            print(f"{self.name} [{pr.rollouts_done}/{pr.rollouts_total} rollouts] {text}{left}",
                  file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class Tracker:
    """A plan's batches counted into :class:`Progress` as they finish (``already``:
    the indices finished before, e.g. a resumed sweep's), shown by a
    :class:`Display` named ``name`` (None: counted, not shown)."""

    def __init__(self, batches, n_conditions: int, already=(), name: str | None = None):
        self.batches_of: dict[int, set[int]] = {}     # condition -> its batch indices
        for b in batches:
            for s in b.slices:
                self.batches_of.setdefault(s.cond, set()).add(b.index)
        self.done = set(already)
        self.pr = Progress(rollouts_total=sum(b.n_rollouts for b in batches), conditions_total=n_conditions,
                           rollouts_done=sum(b.n_rollouts for b in batches if b.index in self.done))
        self.pr.conditions_done = self._conditions_done()
        self.disp = Display(self.pr, name) if name else None

    def _conditions_done(self) -> int:
        return sum(1 for bs in self.batches_of.values() if bs <= self.done)

    def finished(self, b, flight_s: float, run_s: float, compile_s: float) -> None:
        self.done.add(b.index)
        pr = self.pr
        pr.rollouts_done += b.n_rollouts
        pr.conditions_done = self._conditions_done()
        pr.flight_s += flight_s
        pr.run_s += run_s
        pr.compile_s += compile_s
        if self.disp:
            self.disp.update(b.n_rollouts)

    def close(self) -> None:
        if self.disp:
            self.disp.close()

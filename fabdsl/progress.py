"""The progress line of a fit: ``fabdsl fit`` shows it on stderr, ``fd.fit(progress=True)``
too.

One plain line, rewritten in place on a terminal and printed every 10 s otherwise, with
the time since the fit started, the restart running (r of R), its stage, iteration and
K, and the best criterion so far (of the finished restarts' and the running one's kept
path). `finish` writes the last line: the selected
model, so that the last thing shown is never a K that was not selected.
"""

from __future__ import annotations

import sys
import time


class Progress:
    """A fit's progress line; called by the engine with the path state after every
    iteration.

    Parameters
    ----------
    restarts
        R, the restarts the fit runs (shown as "restart r/R"); None if unknown.
    stream
        Where the line goes (default: stderr).
    """

    def __init__(self, restarts: int | None = None, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every = 0.2 if self.tty else 10.0
        self.restarts = restarts
        self.started = time.monotonic()
        self.last = -float("inf")
        self.shown = False
        self.restart = 0
        self.finals: list[float] = []  # the kept criterion of each finished restart
        self.kept = None  # the current restart's latest criterion on its kept path

    @property
    def best(self) -> float | None:
        """The best criterion so far: of the finished restarts and of the kept path of the
        running one (a move candidate being screened is not kept, so it does not count)."""
        values = self.finals + ([] if self.kept is None else [self.kept])
        return max(values) if values else None

    def elapsed(self) -> str:
        seconds = time.monotonic() - self.started
        minutes, sec = divmod(seconds, 60)
        return f"{int(minutes)}:{sec:04.1f}" if minutes else f"{sec:.1f} s"

    def __call__(self, state) -> None:
        stage = state.history[-1].get("stage", "") if state.history else ""
        restart = self.restart
        for entry in state.history:  # a path's first iterations name its restart
            if str(entry.get("stage", "")).startswith("restart "):
                restart = int(entry["stage"].split()[1])
                break
        if restart != self.restart:
            # restarts run one after the other, each ending on its kept state's polish:
            # the previous restart's last kept value is its final criterion
            if self.kept is not None:
                self.finals.append(self.kept)
            self.restart, self.kept = restart, None
        if stage.startswith("restart ") or stage == "polish":
            self.kept = float(state.wfic)
        now = time.monotonic()
        if now - self.last < self.every:
            return
        self.last = now
        moves = sum(1 for h in state.history if h.get("event") == "move")
        of = f"/{self.restarts}" if self.restarts else ""
        what = "moves" if not stage.startswith("restart") else "FAB path"
        best = "-" if self.best is None else f"{self.best:.3f}"
        self._write(f"{self.elapsed():>9}  restart {self.restart + 1}{of}  {what:<8} "
                    f"iter {state.n_iter:>4}  K={state.K:<2} criterion {state.wfic:>12.3f}  "
                    f"best {best:>12}  moves {moves}")

    def _write(self, line: str, final: bool = False) -> None:
        if self.tty:
            self.stream.write("\r\x1b[K" + line + ("\n" if final else ""))
            self.shown = not final
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def finish(self, result) -> None:
        """The last line: the model the fit selected."""
        self._write(f"{self.elapsed():>9}  done: selected K = {result.n_states}, "
                    f"{result.criterion} {result.wfic:.3f} (best of "
                    f"{len(result.restarts) or 1} restart(s))", final=True)

    def close(self) -> None:
        """End the line (after an error: nothing selected)."""
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()
            self.shown = False

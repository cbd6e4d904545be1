"""What the three fuzzers (fuzz_pack.py, fuzz_scene.py, fuzz_source.py) share: the run's clock and
its tally (outcomes, mutations, the slowest case, peak resident size, distinct findings by the
exception's type and where it was raised) and the summary they print."""
from __future__ import annotations

import collections
import resource
import time
import traceback
from pathlib import Path


class Tally:
    """One fuzzing run: :meth:`more` says whether to go on (``runs`` cases, else ``seconds``),
    :meth:`run` exercises one case, :meth:`report` prints the summary."""

    def __init__(self, runs: int | None, seconds: float):
        self.runs, self.seconds = runs, seconds
        self.outcomes, self.by_kind = collections.Counter(), collections.Counter()
        self.findings: dict[tuple, dict] = {}
        self.slowest = (0.0, "")
        self.n = 0
        self.rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        self.t0 = time.perf_counter()
        self.elapsed = 0.0

    def start(self) -> None:
        """Start the clock (after the set-up)."""
        self.t0 = time.perf_counter()

    def more(self) -> bool:
        if self.runs is not None:
            return self.n < self.runs
        return time.perf_counter() < self.t0 + self.seconds

    def run(self, kind: str, exercise, **keep) -> dict | None:
        """``exercise()`` (returns the outcome's name) as the case of mutation ``kind``; any exception is
        a finding, kept with ``keep``.  Returns the finding when it is a new one, else None."""
        t = time.perf_counter()
        new = None
        try:
            outcome = exercise()
        except Exception as err:  # noqa: BLE001 (every other exception is what we are looking for)
            tb = traceback.extract_tb(err.__traceback__)[-1]
            where = (type(err).__name__, Path(tb.filename).name, tb.lineno)
            outcome = "finding"
            f = self.findings.setdefault(where, {"count": 0, "kind": kind, "message": str(err)[:200], **keep})
            f["count"] += 1
            if f["count"] == 1:
                new = {"where": where, **f}
        dt = time.perf_counter() - t
        if dt > self.slowest[0]:
            self.slowest = (dt, kind)
        self.outcomes[outcome] += 1
        self.by_kind[kind] += 1
        self.n += 1
        self.elapsed = time.perf_counter() - self.t0
        return new

    def report(self, header: str = "") -> int:
        """Print the summary (``header``: more words for the first line); 1 if anything was found."""
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        n, elapsed = self.n, max(self.elapsed, 1e-9)
        print(f"executions: {n} in {elapsed:.1f} s ({n / elapsed:.0f}/s){header}")
        print("outcomes:   " + ", ".join(f"{k} {v}" for k, v in sorted(self.outcomes.items())))
        print("mutations:  " + ", ".join(f"{k} {v}" for k, v in sorted(self.by_kind.items())))
        print(f"slowest:    {self.slowest[0] * 1000:.1f} ms ({self.slowest[1]}); peak RSS {rss1 / 1024:.0f} MiB "
              f"(+{(rss1 - self.rss0) / 1024:.0f} MiB during the run)")
        print(f"findings:   {len(self.findings)} distinct")
        for (etype, fname, line), f in self.sorted_findings():
            print(f"  {etype} at {fname}:{line} x{f['count']} (mutation {f['kind']}): {f['message']}")
        return 1 if self.findings else 0

    def sorted_findings(self):
        return sorted(self.findings.items(), key=lambda kv: -kv[1]["count"])

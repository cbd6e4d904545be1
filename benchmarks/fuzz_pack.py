"""Fuzz the .lodpack reader: mutate a small valid pack, open and use it, report what escapes.

    python benchmarks/fuzz_pack.py --seconds 60            # or --runs 100000
    python benchmarks/fuzz_pack.py --seconds 30 --save findings/
    python benchmarks/fuzz_pack.py --seconds 60 --base meshopt   # only the format 1.4 base

Each execution applies one random mutation (byte flips, truncation, header fields, manifest values /
deletions / insertions / text edits re-checksummed, blob payloads re-checksummed, blobs declared near
or past the size limits, imposter entries with hostile fields such as 2**70, 10**400 or 1e999, textures
of odd shapes, meshopt streams cut, extended, corrupted or holding hostile values: see
``tests/corpus/make_corpus.py``) to one of two base packs (``--base``: the raw/zlib pack, the same
content with meshopt-encoded level arrays (format 1.4), or both in turn), writes the file and calls
``exercise`` on it (open, every level's arrays, groups, textures, info and its JSON, imposter).  One
execution in three reads with tiny limits (``instlod.runtime.limits``: 256 bytes a blob, 1 KiB a pack),
so that the limit checks meet real blobs too.  An outcome is "valid" or "rejected" (PackFormatError);
anything else is a finding, grouped by exception type and the line that raised it.  Also reported:
executions per second, the slowest execution and the peak resident memory (bounded time and memory).
"""
from __future__ import annotations

import argparse
import collections
import importlib.util
import random
import resource
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _small_limits():
    """Limits small enough that the base pack's own blobs meet them."""
    from instlod.runtime.limits import Limits  # noqa: PLC0415

    return Limits(blob_bytes=256, pack_bytes=1024)


def _load_corpus_module():
    spec = importlib.util.spec_from_file_location("make_corpus", ROOT / "tests" / "corpus" / "make_corpus.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=None, help="stop after this many executions")
    ap.add_argument("--seconds", type=float, default=30.0, help="stop after this many seconds [30]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", type=Path, default=None, help="write one file per distinct finding here")
    ap.add_argument("--no-imposter", action="store_true", help="do not exercise the imposter reader")
    ap.add_argument("--base", choices=("raw", "meshopt", "both"), default="both",
                    help="the pack mutated: raw/zlib blobs, meshopt streams (format 1.4), or both in turn [both]")
    args = ap.parse_args(argv)

    mc = _load_corpus_module()
    small = _small_limits()
    rng = random.Random(args.seed)
    outcomes = collections.Counter()
    by_kind = collections.Counter()
    findings: dict[tuple, dict] = {}
    slowest = (0.0, "")
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with tempfile.TemporaryDirectory(prefix="instlod-fuzz-") as tmp:
        bases = []
        if args.base in ("raw", "both"):
            bases.append(mc.base_pack(Path(tmp) / "base.lodpack"))
        if args.base in ("meshopt", "both"):
            bases.append(mc.base_pack_meshopt(Path(tmp) / "base14.lodpack"))
        path = Path(tmp) / "case.lodpack"
        t_end = time.perf_counter() + args.seconds
        n = 0
        t0 = time.perf_counter()
        while (args.runs is None or n < args.runs) and (args.runs is not None or time.perf_counter() < t_end):
            kind, data = mc.mutate(bases[n % len(bases)], rng)
            path.write_bytes(data)
            t = time.perf_counter()
            limits = small if rng.random() < 1 / 3 else None
            try:
                outcome = mc.exercise(path, imposter=not args.no_imposter, limits=limits)
            except Exception as err:  # noqa: BLE001 (every other exception is what we are looking for)
                tb = traceback.extract_tb(err.__traceback__)[-1]
                where = (type(err).__name__, Path(tb.filename).name, tb.lineno)
                outcome = "finding"
                f = findings.setdefault(where, {"count": 0, "kind": kind, "message": str(err)[:200],
                                                "data": data})
                f["count"] += 1
            dt = time.perf_counter() - t
            if dt > slowest[0]:
                slowest = (dt, kind)
            outcomes[outcome] += 1
            by_kind[kind] += 1
            n += 1
        elapsed = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    print(f"executions: {n} in {elapsed:.1f} s ({n / elapsed:.0f}/s), seed {args.seed}, base {args.base}")
    print("outcomes:   " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
    print("mutations:  " + ", ".join(f"{k} {v}" for k, v in sorted(by_kind.items())))
    print(f"slowest:    {slowest[0] * 1000:.1f} ms ({slowest[1]}); peak RSS {rss1 / 1024:.0f} MiB "
          f"(+{(rss1 - rss0) / 1024:.0f} MiB during the run)")
    print(f"findings:   {len(findings)} distinct")
    for (etype, fname, line), f in sorted(findings.items(), key=lambda kv: -kv[1]["count"]):
        print(f"  {etype} at {fname}:{line} x{f['count']} (mutation {f['kind']}): {f['message']}")
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            (args.save / f"{etype}-{fname}-{line}.lodpack").write_bytes(f["data"])
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())

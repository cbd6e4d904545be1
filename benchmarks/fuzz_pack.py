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
import importlib.util
import random
import sys
import tempfile
from pathlib import Path

from fuzzing import Tally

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
    tally = Tally(args.runs, args.seconds)
    with tempfile.TemporaryDirectory(prefix="instlod-fuzz-") as tmp:
        bases = []
        if args.base in ("raw", "both"):
            bases.append(mc.base_pack(Path(tmp) / "base.lodpack"))
        if args.base in ("meshopt", "both"):
            bases.append(mc.base_pack_meshopt(Path(tmp) / "base14.lodpack"))
        path = Path(tmp) / "case.lodpack"
        tally.start()
        while tally.more():
            kind, data = mc.mutate(bases[tally.n % len(bases)], rng)
            path.write_bytes(data)
            limits = small if rng.random() < 1 / 3 else None
            tally.run(kind, lambda: mc.exercise(path, imposter=not args.no_imposter, limits=limits), data=data)
    status = tally.report(f", seed {args.seed}, base {args.base}")
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
        for (etype, fname, line), f in tally.sorted_findings():
            (args.save / f"{etype}-{fname}-{line}.lodpack").write_bytes(f["data"])
    return status


if __name__ == "__main__":
    sys.exit(main())

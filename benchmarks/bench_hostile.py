"""The hostile-input corpus of issue 8: malformed and valid-but-wrong recordings vs ``magfg localize``.

Target: over ≥ 2,000 mutated recordings, 0 tracebacks, 0 crashes, 0 hangs and 0 estimates
marked ``ok`` that are more than 20 mm and 5 σ off the truth (σ along the error direction,
from the estimate's own covariance: tests/hostile/judge.py). Every item is run with the
smoother, the batch, the static batch (static sensors only) and the EKF, each through
``magfg.cli.main`` in a worker process with a timeout. Prints a table per mutation kind and
method, the failures grouped by message, the worst offenders, and the refusal messages;
writes every run as one JSON line (``--out``). The generator is tests/hostile/corpus.py.

Run the corpus:  python benchmarks/bench_hostile.py --items 2000 --seed 0 [--workers 2 --timeout 120]
Reproduce a run: python benchmarks/bench_hostile.py --seed 0 --item 123 --method batch
                 (writes the item's file to --keep and prints the magfg command that shows the output)
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from tqdm import tqdm  # noqa: E402

from hostile.corpus import KINDS, make_item, write_item  # noqa: E402
from hostile.report import Record, failure_groups, is_failure, refusal_messages, table, worst_offenders  # noqa: E402
from hostile.run import METHOD_ARGS, command_line, run_corpus  # noqa: E402


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--items", type=int, default=2000, help="corpus items (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="corpus seed (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--timeout", type=float, default=120.0, help="s per run before it counts as a hang (default 120)")
    parser.add_argument("--item", type=int, help="reproduce this one item only")
    parser.add_argument("--method", choices=tuple(METHOD_ARGS), help="with --item: only this method")
    parser.add_argument("--keep", default="benchmarks/out/hostile", help="with --item: where to write its file")
    parser.add_argument("--out", default="benchmarks/out/hostile.jsonl", help="JSON lines of every run")
    parser.add_argument("--worst", type=int, default=25, help="worst offenders to list (default 25)")
    return parser.parse_args()


def reproduce(args):
    item = make_item(args.seed, args.item)
    keep = Path(args.keep)
    keep.mkdir(parents=True, exist_ok=True)
    path = write_item(item, keep / f"item-{args.seed}-{args.item}.h5")
    print(f"item {args.seed}/{args.item}: {item.kind}: {item.detail}\n  base: {item.base}\n  file: {path}")
    methods = [args.method] if args.method else None
    with tempfile.TemporaryDirectory() as workdir:
        for _, _, method, result in run_corpus([(args.seed, args.item, methods)], workdir, 1, args.timeout):
            print(f"  magfg {' '.join(command_line(path, method))}\n    -> {json.dumps(result)}")


def main():
    args = parse_args()
    if args.item is not None:
        return reproduce(args)
    records = []
    start = time.perf_counter()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tasks = [(args.seed, i, None) for i in range(args.items)]
    kinds = {i: KINDS[i % len(KINDS)] for i in range(args.items)}
    with tempfile.TemporaryDirectory() as workdir, open(out, "w") as jsonl, \
            tqdm(total=args.items, unit="item", file=sys.stderr, desc="hostile corpus") as bar:
        for seed, index, method, result in run_corpus(tasks, workdir, args.workers, args.timeout, bar.update):
            detail = result.pop("detail", None) or make_item(seed, index).detail  # hang/crash: rebuild to describe
            record = Record(seed, index, kinds[index], detail, method, result)
            records.append(record)
            jsonl.write(json.dumps({"seed": seed, "index": index, "kind": record.kind, "detail": detail, "method": method,
                                    **result}) + "\n")
            bar.set_postfix(failures=sum(is_failure(r) for r in records), refresh=False)
    elapsed = time.perf_counter() - start
    print(f"hostile corpus: seed {args.seed}, {args.items} items ({len(KINDS)} kinds), {len(records)} runs, "
          f"{args.workers} workers, timeout {args.timeout:g} s: {elapsed:.0f} s ({elapsed / 60:.1f} min)")
    print("\n".join(table(records)))
    print("\nFailures (traceback, crash, hang, odd exit; ok estimates > 20 mm and > 5 σ off), by message:")
    print("\n".join(failure_groups(records)) or "  none")
    print(f"\nWorst offenders (confidently wrong ok estimates, largest error first, {args.worst} at most):")
    print("\n".join(worst_offenders(records, args.worst)) or "  none")
    print("\nMost common refusal / no-ok messages per kind:")
    print("\n".join(refusal_messages(records)))
    print(f"\nevery run: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Is tracker B better than tracker A on a split, or is the difference noise? A paired bootstrap.

Both prediction folders (``echotrack eval --out DIR`` writes ``DIR/predictions``) are scored with TrackEval;
then the split's sequences are resampled with replacement (the same draw for both) and TrackEval's
COMBINED HOTA recomputed, ``--resamples`` times. Prints both HOTAs, the difference, its 95 % interval
and the share of resamples in which B wins; ``--json`` writes them.

    python research/compare_evals.py --data data/echosynth-test --a A/eval/predictions \\
        --b B/eval/predictions

Repeat ``--data``, ``--a`` and ``--b`` (in the same order) to pool the sequences of several sets into one
comparison, e.g. the test set and the validation set (the interval narrows with the number of sequences;
TrackEval's combined HOTA is then over all of them)::

    python research/compare_evals.py --data data/echosynth-test --a A/eval/predictions --b B/eval/predictions \
        --data data/echosynth-val-20 --a A/eval-val20/predictions --b B/eval-val20/predictions

Why: on ~140 sequences, runs whose validation HOTA rose by a point or more fell on the test set as often
as not (README, "Results"); read a difference whose interval spans 0 as no difference.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model.evaluation.metrics import evaluate_predictions_dir, paired_bootstrap


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, action="append", help="dataset root (repeat to pool several)")
    p.add_argument("--split", default="test")
    p.add_argument("--a", type=Path, required=True, action="append",
                   help="prediction folder of tracker A (the reference), one per --data")
    p.add_argument("--b", type=Path, required=True, action="append",
                   help="prediction folder of tracker B, one per --data")
    p.add_argument("--resamples", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = p.parse_args()
    if args.resamples < 1:
        raise SystemExit("--resamples must be >= 1")
    if not len(args.data) == len(args.a) == len(args.b):
        raise SystemExit(f"give one --a and one --b per --data: got {len(args.data)} --data, {len(args.a)} --a, "
                         f"{len(args.b)} --b")
    raw_a, raw_b = {}, {}
    for index, (data, a, b) in enumerate(zip(args.data, args.a, args.b)):
        prefix = f"{index}/" if len(args.data) > 1 else ""  # two sets may name their sequences alike
        for raw, folder in ((raw_a, a), (raw_b, b)):
            raw.update({prefix + name: value for name, value in
                        evaluate_predictions_dir(data, args.split, folder, include_raw=True)["raw"].items()})
    r = paired_bootstrap(raw_a, raw_b, args.resamples, args.seed)
    print(f"{r['num_sequences']} sequences of {' + '.join(args.data)} ({args.split}), {r['resamples']} paired "
          "resamples")
    print(f"HOTA A {r['a']:.2f} ({' + '.join(map(str, args.a))})\nHOTA B {r['b']:.2f} "
          f"({' + '.join(map(str, args.b))})")
    print(f"B - A: {r['diff']:+.2f}, 95 % interval [{r['ci_low']:+.2f}, {r['ci_high']:+.2f}], "
          f"B higher in {100 * r['p_b_better']:.1f} % of resamples")
    if args.json is not None:
        args.json.write_text(json.dumps({**r, "a_predictions": [str(a) for a in args.a],
                                         "b_predictions": [str(b) for b in args.b], "data": args.data}, indent=2))


if __name__ == "__main__":
    main()

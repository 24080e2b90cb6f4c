"""Is tracker B better than tracker A on a split, or is the difference noise? A paired bootstrap.

Both prediction folders (``echotrack eval --out DIR`` writes ``DIR/predictions``) are scored with TrackEval;
then the split's sequences are resampled with replacement (the same draw for both) and TrackEval's
COMBINED HOTA recomputed, ``--resamples`` times. Prints both HOTAs, the difference, its 95 % interval
and the share of resamples in which B wins; ``--json`` writes them.

    python scripts/compare_evals.py --data data/echosynth-test --a runs/edge-15/eval/predictions \\
        --b runs/edge-20/eval/predictions

Why: on ~140 sequences, runs whose validation HOTA rose by a point or more fell on the test set as often
as not (README, "Results"); read a difference whose interval spans 0 as no difference.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model.evaluation import evaluate_predictions_dir, paired_bootstrap


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument("--split", default="test")
    p.add_argument("--a", type=Path, required=True, help="prediction folder of tracker A (the reference)")
    p.add_argument("--b", type=Path, required=True, help="prediction folder of tracker B")
    p.add_argument("--resamples", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = p.parse_args()
    if args.resamples < 1:
        raise SystemExit("--resamples must be >= 1")
    raw_a = evaluate_predictions_dir(args.data, args.split, args.a, include_raw=True)["raw"]
    raw_b = evaluate_predictions_dir(args.data, args.split, args.b, include_raw=True)["raw"]
    r = paired_bootstrap(raw_a, raw_b, args.resamples, args.seed)
    print(f"{r['num_sequences']} sequences of {args.data} ({args.split}), {r['resamples']} paired resamples")
    print(f"HOTA A {r['a']:.2f} ({args.a})\nHOTA B {r['b']:.2f} ({args.b})")
    print(f"B - A: {r['diff']:+.2f}, 95 % interval [{r['ci_low']:+.2f}, {r['ci_high']:+.2f}], "
          f"B higher in {100 * r['p_b_better']:.1f} % of resamples")
    if args.json is not None:
        args.json.write_text(json.dumps({"a": str(args.a), "b": str(args.b), "data": args.data, **r}, indent=2))


if __name__ == "__main__":
    main()

"""Bundles a trained run as the default model (echotrack/models/default/): the weights (stored as float16,
loaded back into float32), the resolved config, and a model card written from the run's metrics.csv
and an `echotrack eval` metrics.json. Every number in the card comes from those files.

``--retune`` changes only the tracker settings of an existing bundle (``--set-tracker
refer_momentum=0.7 ...``, chosen with scripts/tune_thresholds.py) and rewrites the card's status and test
metrics from ``--eval`` (made with those settings); the training history in the card stays. Re-export the
bundle afterwards (``echotrack export --weights default --out echotrack/models/default``) so that its
manifest carries them::

    python scripts/bundle_default_model.py --retune --set-tracker refer_momentum=0.7 report_threshold=0.65 \
        --eval EVAL_OUT/metrics.json --tune-command "..." --eval-command "..." --eval-note "..."
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from pathlib import Path

import torch

from echotrack.config import EchoTrackConfig
from echotrack.models import DEFAULT_DIR
from model.training.train import _parse_override  # train --set's FIELD=VALUE (VALUE as JSON)

METRICS = ("HOTA", "DetA", "AssA", "MOTA", "IDF1", "DetRe", "DetPr", "AssRe", "AssPr", "LocA")


def _table(rows: list[tuple[str, int, dict]]) -> str:
    out = ["| rows | sequences | " + " | ".join(METRICS) + " |", "|" + "---|" * (len(METRICS) + 2)]
    for label, n, m in rows:
        out.append(f"| {label} | {n} | " + " | ".join(f"{m[k]:.2f}" for k in METRICS) + " |")
    return "\n".join(out)


def _stage_position(stage: dict) -> str:
    """Where in its run a speech stage ran: ``after epoch 3`` or ``after 360 clips of epoch 2``."""
    if stage["step_in_epoch"] == 0:
        return f"after epoch {stage['epoch']}"
    return f"after {stage['step_in_epoch']} clips of epoch {stage['epoch'] + 1}"


def _status(report: dict) -> str:
    met = report["HOTA"] >= 50
    status = (f"{'Reaches' if met else 'Does not reach'} the project's target of HOTA >= 50 on this test set "
              f"(HOTA {report['HOTA']:.2f}).")
    if not met:
        status += " It is a checkpoint of a run still in progress (DEVELOPERS.md: continue it, refresh this bundle)."
    return status


def _metrics_section(tracker: dict, report: dict, eval_note: str) -> str:
    """The card's "Test metrics" section: the tracker settings and the eval table with its breakdowns."""
    rows = [("COMBINED", report["num_sequences"], report["combined"])]
    for key, groups in report.get("breakdown", {}).items():
        for value, m in groups.items():
            rows.append((f"{key}={value}", m.get("num_sequences", 0), m))
    report_line = ("" if tracker.get("report_threshold") is None else
                   f" to be born and > {tracker['report_threshold']} to be reported once tracked")
    overlap = tracker.get("report_overlap_iou", 1.0)
    overlap_line = ("" if overlap >= 1.0 else
                    f"; of two reported tracks whose boxes overlap by IoU > {overlap}, only the older is reported")
    referred = tracker.get("referred_det_threshold")
    birth = (f"{tracker['det_threshold']}" if referred is None else
             f"{tracker['det_threshold']} (or > {referred} when its own refer score is >= "
             f"{tracker.get('referred_det_refer', 0.5)})")
    return f"""## Test metrics (Echo-Synth test set: unseen seed, voices, speeds and noise)

Tracker: class score > {birth}{report_line}, refer score > {tracker['refer_threshold']}, refer-score
moving average {tracker.get('refer_momentum', 0.0)}{overlap_line} (the paper: 0.7 / 0.5 / none / none). {eval_note}

{_table(rows)}
"""


def _previous_card(path: Path) -> dict:
    """What a card this script wrote says about the history it records: hours, runs, the warm-up and speech
    stage lines, the loss table's rows and the reproduce block (for ``--continues-card``)."""
    card = path.read_text()
    hours = re.search(r"in (\d+) run\(s\), ([\d.]+) h of wall time", card)
    block = re.search(r"## Reproduce\n\n```bash\n(.*?)\n```", card, re.S)
    table = card.partition("## Training loss per epoch")[2].partition("## Test metrics")[0]
    rows = [line for line in table.splitlines() if re.match(r"\| \d+ \| \d+ \|", line)]
    if not (hours and block and rows):
        raise SystemExit(f"--continues-card {path}: not a card this script wrote (history, reproduce block or "
                         "loss table not found)")
    # the old card's "(this bundle)" marks what is now an earlier stage
    reproduce = block.group(1).replace(" (this bundle)", "")
    return {"runs": int(hours.group(1)), "hours": float(hours.group(2)), "reproduce": reproduce,
            "lines": [line for line in card.splitlines()
                      if line.startswith(("- speech warm-up", "- speech stage", "- speech encoder", "- weights of"))],
            "rows": rows}


def retune(args: argparse.Namespace) -> None:
    """New tracker settings for the bundle in ``args.out``; the card's status, reproduce block and test
    metrics follow ``args.eval``."""
    if not args.set_tracker:
        raise SystemExit("--retune needs --set-tracker FIELD=VALUE ...")
    state = torch.load(args.out / "model.pt", map_location="cpu", weights_only=False)
    cfg = EchoTrackConfig.from_dict(state["config"]).replace(
        **{f"tracker.{k}": v for k, v in map(_parse_override, args.set_tracker)})
    cfg.validate()
    state["config"] = cfg.to_dict()
    torch.save(state, args.out / "model.pt")
    (args.out / "config.json").write_text(json.dumps(state["config"], indent=2) + "\n")
    report = json.loads(args.eval.read_text())
    card_path = args.out / "MODEL_CARD.md"
    card = card_path.read_text()
    head, sep, _ = card.partition("## Test metrics")
    if not sep or "## Status" not in head or "```\n\n## Training loss" not in head:
        raise SystemExit(f"{card_path} is not a card this script wrote (sections missing)")
    before_status, _, after_status = head.partition("## Status\n\n")
    after_status = after_status.split("\n", 1)[1]  # drop the old status line
    extra = "".join(f"{c}\n" for c in (args.tune_command, args.eval_command) if c)
    end = "```\n\n## Training loss"
    after_status = after_status.replace(end, f"# retuned tracker settings\n{extra}{end}")
    card_path.write_text(f"{before_status}## Status\n\n{_status(report)}\n{after_status}"
                         f"{_metrics_section(state['config']['tracker'], report, args.eval_note)}")
    print(f"retuned {args.out}: tracker {state['config']['tracker']} (HOTA {report['HOTA']:.2f}); "
          "now re-export it: echotrack export --weights default --out " + str(args.out))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--retune", action="store_true", help="only new tracker settings for the bundle in --out")
    p.add_argument("--set-tracker", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="with --retune: tracker fields to set (e.g. refer_momentum=0.7 report_threshold=0.65)")
    p.add_argument("--run", type=Path, help="training run directory")
    p.add_argument("--weights", type=Path, default=None, metavar="DIR",
                   help="bundle these weights instead of --run's: a model soup (research/average_weights.py --out DIR) "
                        "of --run and the bundle it continued; --run's history still goes into the card")
    p.add_argument("--eval", type=Path, required=True, help="metrics.json written by echotrack eval")
    p.add_argument("--data-command", help="the echotrack synth command of the training set")
    p.add_argument("--test-command", help="the echotrack synth command of the test set")
    p.add_argument("--history", type=Path, nargs="*", default=[],
                   help="earlier runs this one continued (--init-from), oldest first: their epochs and time count")
    p.add_argument("--continues-card", type=Path, default=None,
                   help="the card of the bundle this run continued, when its runs are gone (a new checkout): its "
                        "epochs, hours, speech stages and reproduce block carry over, before --history's")
    p.add_argument("--val-command", default=None,
                   help="the echotrack synth command of the validation set the thresholds were chosen on")
    p.add_argument("--tune-command", default=None, help="the scripts/tune_thresholds.py command(s)")
    p.add_argument("--train-command")
    p.add_argument("--eval-command")
    p.add_argument("--eval-note", default="", help="what the evaluated model was, if not the bundled export")
    p.add_argument("--speech-encoder", type=Path, default=None, metavar="FILE",
                   help="the audio encoder the run took with train --speech-init, trained alone "
                        "(research/compare_speech_frontends.py --save): its steps, time and word AUCs go into the card")
    p.add_argument("--speech-encoder-command", default=None, help="the command that trained --speech-encoder")
    p.add_argument("--out", type=Path, default=DEFAULT_DIR)
    return p


def _read_soup(weights: Path | None) -> dict | None:
    """``--weights``' ``soup.json`` (research/average_weights.py); None without ``--weights``."""
    if weights is None:
        return None
    if not (weights / "soup.json").exists():
        raise SystemExit(f"--weights {weights}: no soup.json (write the weights with research/average_weights.py)")
    return json.loads((weights / "soup.json").read_text())


def _write_weights(args: argparse.Namespace) -> dict:
    """``OUT/model.pt`` (float16 weights, config, epoch and the run's speech word head) and ``OUT/config.json``;
    returns the bundled checkpoint as it was read."""
    state = torch.load((args.weights or args.run) / "model.pt", map_location="cpu", weights_only=False)
    half = {k: (v.half() if v.is_floating_point() else v) for k, v in state["model"].items()}
    args.out.mkdir(parents=True, exist_ok=True)
    config = {**state["config"], "name": "default"}  # what `--config default` (echotrack/presets/default.json) names
    bundle = {"model": half, "config": config, "epoch": state["epoch"]}
    checkpoint = args.run / "checkpoint.pt"
    if checkpoint.exists():  # the speech word head travels along, so `train --init-from` can continue from here
        speech = torch.load(checkpoint, map_location="cpu", weights_only=False).get("speech")
        if speech:
            bundle["speech"] = speech
    torch.save(bundle, args.out / "model.pt")
    (args.out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return state


def _run_history(runs: list[Path], first_number: int) -> tuple[list[dict], list[dict], list[dict]]:
    """``(epochs, warm-ups, speech stages)`` of ``runs`` (oldest first, numbered from ``first_number``)."""
    epochs, warmups, stages = [], [], []
    for number, run in enumerate(runs, start=first_number):
        with (run / "metrics.csv").open() as f:
            rows_csv = list(csv.DictReader(f))
        epochs += [{**r, "run": number} for r in rows_csv if r["kind"] == "epoch"]
        # train's own warm-up logs epoch 0; research/speech_stage.py also logs a row (epoch >= 1), but its
        # stages are counted from speech_stages.json, which has their word AUCs
        warmups += [r for r in rows_csv if r["kind"] == "speech_warmup_done" and int(float(r["epoch"])) == 0]
        stages_path = run / "speech_stages.json"  # research/speech_stage.py, between epochs
        stages += [{**st, "run": number} for st in json.loads(stages_path.read_text())] if stages_path.exists() else []
    return epochs, warmups, stages


def _speech_encoder_line(path: Path | None, run_number: int) -> tuple[str, float]:
    """The card's line on an audio encoder trained alone (``--speech-encoder``) and its hours; ``("", 0)``
    without one."""
    if path is None:
        return "", 0.0
    encoder = torch.load(path, map_location="cpu", weights_only=False)
    trained = encoder.get("speech_warmup")
    if not trained or "steps" not in trained:
        raise SystemExit(f"--speech-encoder {path}: no 'speech_warmup' record with its steps "
                         "(write it with research/compare_speech_frontends.py --save)")
    frontend = encoder["config"]["query_encoder"].get("frontend", "conv")
    line = (f"\n- speech encoder trained alone before run {run_number} "
            f"(`research/compare_speech_frontends.py`, {frontend} front end, then `train --speech-init`): "
            f"{trained['steps']} steps from scratch, {trained['seconds'] / 60:.1f} min, final "
            f"bag-of-words loss {trained['loss']:.3f}, content-word AUC on the test voices "
            f"{trained['content_word_auc']:.3f} (colour words {trained['colour_word_auc']:.3f}); it "
            "replaced the audio encoder and word head of the model it continued")
    return line, trained["seconds"] / 3600


def _stage_lines(previous: dict, encoder_line: str, stages: list[dict], soup: dict | None, soup_run: int) -> str:
    """The card's history lines after the warm-up: the earlier card's, the encoder's, each speech stage's and
    the model soup's."""
    soup_line = "" if soup is None else (
        f"\n- weights of run {soup_run}'s bundle: the element-wise mean of "
        f"{' and '.join(f'`{r}`' for r in soup['runs'])} (`research/average_weights.py`; a model soup, Wortsman et "
        "al. 2022), thresholds tuned on it; the speech word head is the run's")
    return "".join(f"\n{line}" for line in previous["lines"]) + encoder_line + "".join(
        f"\n- speech stage {_stage_position(st)} of run {st['run']} (`research/speech_stage.py`"
        f"{', max-pooled word head' if st.get('pool') == 'max' else ''}"
        f"{', words weighed by rarity' if st.get('balance_words') else ''}): "
        f"{st['steps']} steps, {st['seconds'] / 60:.1f} min, content-word AUC on the test voices "
        f"{st['auc_before']:.3f} -> {st['auc_after']:.3f}" for st in stages) + soup_line


def _warmup_line(runs: list[Path], warmups: list[dict]) -> str:
    """The card's line on train's own speech warm-up (the first run's), if any."""
    if not warmups:
        return ""
    summaries = [r / "speech_warmup.json" for r in runs if (r / "speech_warmup.json").exists()]
    vocab = (f" over {int(json.loads(summaries[0].read_text())['vocabulary'])} words"
             if summaries else "")  # speech_warmup.json: newer runs; else only the csv row
    return (f"\n- speech warm-up (`model/training/speech_warmup.py`): {int(float(warmups[0]['step']))} steps, "
            f"{float(warmups[0]['seconds']) / 60:.1f} min, final bag-of-words loss "
            f"{float(warmups[0]['loss']):.3f}{vocab}, then kept as an auxiliary loss")


def _card(args: argparse.Namespace, state: dict, report: dict, previous: dict, soup: dict | None) -> str:
    """The model card of a bundled run (every number from the runs' files and ``--eval``)."""
    runs = [*args.history, args.run]
    epochs, warmups, stages = _run_history(runs, previous["runs"] + 1)
    hours = (sum(float(r["seconds"] or 0) for r in epochs + warmups) + sum(st["seconds"] for st in stages)) / 3600
    encoder_line, encoder_hours = _speech_encoder_line(args.speech_encoder, previous["runs"] + 1)
    hours += previous["hours"]
    hours += encoder_hours
    num_epochs, num_runs = len(epochs) + len(previous["rows"]), previous["runs"] + len(args.history) + 1
    stage_line = _stage_lines(previous, encoder_line, stages, soup, num_runs)
    loss_rows = "\n".join([*previous["rows"], *(
        f"| {r['run']} | {r['epoch']} | {float(r['loss']):.3f} | {float(r['loss_refer'] or 'nan'):.3f} | "
        f"{float(r.get('loss_words') or 'nan'):.3f} | {float(r['seconds'] or 0) / 60:.1f} |" for r in epochs)])
    params = sum(v.numel() for v in state["model"].values())
    reproduce = "\n".join(c for c in (previous["reproduce"], args.data_command, args.test_command, args.val_command,
                                       args.speech_encoder_command, args.train_command, args.tune_command,
                                       args.eval_command) if c)
    return f"""# Default model: EchoTrack `edge` design, trained on Echo-Synth

Written by `scripts/bundle_default_model.py` from the run's `metrics.csv` and `echotrack eval`'s
`metrics.json`; nothing here is typed by hand.

- config: `default` (`config.json` beside this card, `--config default`); {params / 1e6:.2f} M values in the state dict,
  stored as float16 and loaded into float32
- trained for {num_epochs} epochs in {num_runs} run(s), {hours:.2f} h of wall time on a
  2-core CPU (shared with other work while it ran){_warmup_line(runs, warmups)}{stage_line}

## Status

{_status(report)}

## Reproduce

```bash
{reproduce}
```

## Training loss per epoch

| run | epoch | mean loss | refer (last layer) | words | minutes |
|---|---|---|---|---|---|
{loss_rows}

{_metrics_section(state["config"]["tracker"], report, args.eval_note)}"""


def main() -> None:
    p = _parser()
    args = p.parse_args()
    if args.retune:
        retune(args)
        return
    needed = ("run", "train_command", "eval_command")
    needed += () if args.continues_card else ("data_command", "test_command")
    missing = [f"--{name.replace('_', '-')}" for name in needed if getattr(args, name) is None]
    if missing:
        p.error(f"bundling a run needs {', '.join(missing)} (or --retune)")
    soup = _read_soup(args.weights)
    state = _write_weights(args)
    # Every run of the model's history, oldest first (--init-from chains), counts towards its epochs and time.
    previous = _previous_card(args.continues_card) if args.continues_card else {
        "runs": 0, "hours": 0.0, "reproduce": None, "lines": [], "rows": []}
    report = json.loads(args.eval.read_text())
    (args.out / "MODEL_CARD.md").write_text(_card(args, state, report, previous, soup))
    print(f"bundled {args.weights or args.run} into {args.out} (HOTA {report['HOTA']:.2f})")

if __name__ == "__main__":
    main()

"""The soak test, short (issue 44, item 12): scripts/soak.py for a few seconds against a fake-engine server
it starts on loopback; every criterion of its report holds (no frame lost on the well-behaved streams, no
slot held past the send deadline, no 5xx, peak memory within the budget)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_a_short_soak_passes_every_criterion():
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--seconds", "6", "--send-timeout", "1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=400)
    report = json.loads(out.stdout)
    assert out.returncode == 0 and report["ok"], json.dumps(report, indent=1) + out.stderr[-2000:]
    good = report["good_streams"]
    assert good["streams"] == 8 and good["frames_sent"] > 0 and good["frames_lost"] == 0
    assert report["non_reading"]["connections"] >= 1
    assert report["non_reading"]["dropped_by_server"] == report["non_reading"]["connections"]
    assert report["http_5xx"] == {"client": 0, "server_metrics": 0}
    assert report["rss_mb"]["growth"] < report["rss_mb"]["budget"]

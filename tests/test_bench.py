"""The latency benchmark runs end to end and prints every row and the targets (a smoke run: it
times nothing that a test asserts on)."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_latency_bench_prints_every_row_and_the_targets():
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "latency.py"), "--calls", "3", "--batch", "2",
         "--models", "tvae", "physics", "--dtypes", "float32"],
        capture_output=True, text=True, timeout=300, check=True, cwd=ROOT).stdout
    for row in ("predict ", "predict+moments", "predict, 5 times", "sample() alone", "ort ",
                "ort+numpy", "session observe", "session predict"):
        assert re.search(rf"^tvae/float32 +{re.escape(row)}.*median +\d+\.\d+ ms", out, re.M), row
    assert re.search(r"^physics +predict +median", out, re.M)
    assert re.search(r"^tvae/float32 +batch of 2: median", out, re.M)
    targets = out.split("targets (issue 12")[1].splitlines()[1:]
    assert [line.split()[0] for line in targets] == ["tvae/float32", "tvae/float32", "physics",
                                                     "ORT", "5"]
    assert all(line.rstrip().endswith(("met", "missed")) for line in targets)

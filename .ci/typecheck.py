"""mypy on companion/ and drivers/ against a baseline: fails on any error that the baseline does not
hold (counted per file and error code, so moved lines do not matter), and says where the baseline can
shrink. The baseline is what the code had when the check was introduced (mostly Optional narrowing
that mypy cannot follow); it may only go down.

    python .ci/typecheck.py             # check (CI)
    python .ci/typecheck.py --update    # rewrite .ci/mypy-baseline.json after fixing errors
"""

from __future__ import annotations

import collections
import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ROOT / ".ci" / "mypy-baseline.json"
ERROR = re.compile(r"^(?P<file>[^:]+):\d+: error: .*\[(?P<code>[a-z-]+)\]$")


def mypy_errors() -> tuple[collections.Counter, list[str]]:
    proc = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True, check=False)
    if proc.returncode not in (0, 1):
        sys.exit(f"mypy failed to run (exit {proc.returncode}):\n{proc.stderr or proc.stdout}")
    lines = [line for line in proc.stdout.splitlines() if ERROR.match(line)]
    return collections.Counter(f"{m['file']} [{m['code']}]" for m in map(ERROR.match, lines)), lines


def main() -> int:
    counts, lines = mypy_errors()
    if "--update" in sys.argv:
        BASELINE.write_text(json.dumps(dict(sorted(counts.items())), indent=1) + "\n")
        print(f"baseline: {sum(counts.values())} errors in {len({k.split()[0] for k in counts})} files")
        return 0
    baseline = collections.Counter(json.loads(BASELINE.read_text()))
    new = {key: n - baseline[key] for key, n in counts.items() if n > baseline[key]}
    fewer = {key: baseline[key] - counts[key] for key in baseline if counts[key] < baseline[key]}
    for key, n in sorted(new.items()):
        file, code = key.split()
        print(f"{n} new {code} error(s) in {file}:")
        print("\n".join(f"  {line}" for line in lines if line.startswith(file + ":") and line.endswith(code)))
    if fewer:
        print(f"{sum(fewer.values())} baseline error(s) fixed: run `python .ci/typecheck.py --update`")
    print(f"mypy: {sum(counts.values())} errors, baseline {sum(baseline.values())}, new {sum(new.values())}")
    return 1 if new else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Wall time of the README's main command (train quick, adapt, certify, HTML report), stage by stage.

Reads the first bash block of README.md, drops the install steps (venv, pip, mkdir), runs the rest
with this Python (the package installed) in a fresh temporary folder, and prints one JSON line per
stage and one for the whole command.

  python benchmarks/main_command.py [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import shlex
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent


def stages() -> list[list[str]]:
    block = re.findall(r"```bash\n(.*?)\n```", (ROOT / "README.md").read_text(), flags=re.DOTALL)[0]
    out = []
    for part in block.split("&&"):
        argv = shlex.split(part.strip())
        if not argv or argv[0] in ("python3", "mkdir") or "pip" in argv[0]:
            continue  # install steps and folder creation
        if argv[0].endswith("python"):
            argv[0] = sys.executable
        out.append(argv)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeat", type=int, default=1)
    args = p.parse_args()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for rep in range(args.repeat):
        with tempfile.TemporaryDirectory() as d:
            (pathlib.Path(d) / "out").mkdir()
            total = 0.0
            for argv in stages():
                t0 = time.perf_counter()
                r = subprocess.run(argv + ["--no-progress"], cwd=d, env=env, capture_output=True, text=True)
                dt = time.perf_counter() - t0
                if r.returncode != 0:
                    raise SystemExit(f"stage failed: {' '.join(argv)}\n{r.stderr}")
                total += dt
                print(json.dumps({"figure": "main_command_stage", "repeat": rep, "stage": argv[2] if argv[1] == "-m" else argv[1], "seconds": dt}), flush=True)
            print(json.dumps({"figure": "main_command", "repeat": rep, "seconds": total, "cores": os.cpu_count()}), flush=True)


if __name__ == "__main__":
    main()

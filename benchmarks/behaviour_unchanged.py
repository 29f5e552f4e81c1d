"""Same seed, same results across two code versions: training bit-identical, certificates identical
in their figures and proof arrays.

Checks out REV (default: the parent of HEAD) into a temporary git worktree, then, with that code and
with the working tree's, (1) meta-trains the quick pendulum (seed 0) and adapts it to m=3, L=1, b=1
for 2 iterations, comparing every tensor of both checkpoints; (2) certifies the CI checkpoint
(configs/ci/pendulum_adapted.pt, certify/ci_gate.sh's settings) and the adapted checkpoint of (1),
comparing every figure's value and evidence and every array of the proof file. Prints one line per
comparison and exits 1 if any differs. About a minute on 2 cores.

Example (the package restructuring against the code before it):
  python benchmarks/behaviour_unchanged.py --rev 3979c4b --new 690fd61
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
CI_ARGS = ["--ckpt", str(ROOT / "configs/ci/pendulum_adapted.pt"), "--system", "pendulum", "--time", "continuous",
           "--quick", "--no-time-limits", "--seed", "0", "--no-progress"]


def _run(code: pathlib.Path, *args: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(code))
    subprocess.run([sys.executable, "-m", *args], cwd=code, env=env, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)


def _tensors(d, prefix: str = "") -> dict:
    if isinstance(d, dict):
        return {k2: v2 for k, v in d.items() for k2, v2 in _tensors(v, f"{prefix}/{k}").items()}
    return {prefix: d} if torch.is_tensor(d) else {}


def same_checkpoint(a: pathlib.Path, b: pathlib.Path) -> tuple[bool, str]:
    ta, tb = (_tensors(torch.load(p, weights_only=True)) for p in (a, b))
    same = ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)
    return same, f"{len(ta)} tensors"


def same_certificate(a: pathlib.Path, b: pathlib.Path) -> tuple[bool, str]:
    fa, fb = (json.loads(p.read_text())["figures"] for p in (a, b))
    differ = sorted(k for k in set(fa) | set(fb)
                    if (fa.get(k) or {}).get("value") != (fb.get(k) or {}).get("value")
                    or (fa.get(k) or {}).get("evidence") != (fb.get(k) or {}).get("evidence"))
    pa, pb = (np.load(p.with_name(p.stem + ".proof.npz")) for p in (a, b))
    arrays = sorted(pa.files) == sorted(pb.files) and all(np.array_equal(pa[k], pb[k]) for k in pa.files)
    return not differ and arrays, f"{len(fa)} figures, {len(pa.files)} proof arrays" + (f"; differ: {differ}" if differ else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rev", default="HEAD~1", help="the other code version (a git revision; default HEAD~1)")
    ap.add_argument("--new", default=None, help="compare with this revision instead of the working tree")
    args = ap.parse_args(argv)
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        old, new = tmp / "code", (tmp / "code_new" if args.new else ROOT)
        subprocess.run(["git", "worktree", "add", "-q", "--detach", str(old), args.rev], cwd=ROOT, check=True)
        if args.new:
            subprocess.run(["git", "worktree", "add", "-q", "--detach", str(new), args.new], cwd=ROOT, check=True)
        try:
            for name, code in (("old", old), ("new", new)):
                out = tmp / name
                out.mkdir()
                _run(code, "train.run", "--system", "pendulum", "--quick", "--seed", "0", "--no-progress", "--out",
                     str(out / "meta.pt"))
                _run(code, "train.adapt", "--ckpt", str(out / "meta.pt"), "--xi", "m=3,L=1,b=1", "--iterations", "2",
                     "--no-progress", "--out", str(out / "adapted.pt"))
                _run(code, "certify.run", *CI_ARGS, "--out", str(out / "ci.cert.json"))
                _run(code, "certify.run", "--ckpt", str(out / "adapted.pt"), "--system", "pendulum", "--no-progress", "--out", str(out / "adapted.cert.json"))
            for what, fn, f in (("meta-trained checkpoint", same_checkpoint, "meta.pt"),
                                ("adapted checkpoint", same_checkpoint, "adapted.pt"),
                                ("CI checkpoint's certificate", same_certificate, "ci.cert.json"),
                                ("adapted checkpoint's certificate", same_certificate, "adapted.cert.json")):
                same, detail = fn(tmp / "old" / f, tmp / "new" / f)
                ok &= same
                print(f"{what:<34} {'identical' if same else 'DIFFERENT'} ({detail})")
        finally:
            for w in (old, new) if args.new else (old,):
                subprocess.run(["git", "worktree", "remove", "--force", str(w)], cwd=ROOT, check=False)
    print(f"{args.rev} vs {args.new or 'the working tree'}: {'the same' if ok else 'not the same'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

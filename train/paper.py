"""The paper's experiments on their defaults, one after another (README's main job).

    python train/paper.py            # discrete uav_grid, continuous new_target and final_cost
    python train/paper.py --only discrete

Each experiment is its own Hydra run (its own run directory, results.json, figures and
tensorboard logs); this script only runs them in turn and stops at the first failure.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
EXPERIMENTS = {
    "discrete": [HERE / "discrete.py"],
    "continuous_new_target": [HERE / "continuous.py", "experiment=new_target"],
    "continuous_final_cost": [HERE / "continuous.py", "experiment=final_cost"],
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=sorted(EXPERIMENTS), action="append", help="run only these (repeatable)")
    args = parser.parse_args()
    for name in args.only or EXPERIMENTS:
        print(f"\n=== {name} ===", flush=True)
        done = subprocess.run([sys.executable, *map(str, EXPERIMENTS[name])])
        if done.returncode:
            print(f"{name} failed with exit code {done.returncode}", file=sys.stderr)
            return done.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main())

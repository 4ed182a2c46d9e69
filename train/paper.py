"""The paper's experiments on their defaults, one after another (README's main job).

    python train/paper.py                  # discrete; then per continuous example: learned values, closed loop
    python train/paper.py --only discrete
    python train/paper.py --no-learned     # the continuous examples without the learned values
    python train/paper.py device=cuda      # KEY=VALUE: an override for every experiment that takes it (device, dtype, seed, quick, ...)

Each experiment is its own Hydra run (its own run directory, results.json, figures and
tensorboard logs); this script only runs them in turn and stops at the first failure. Per
continuous example, train/desirability.py first trains the learned values on the default schedule
(MAIN_JOB_SCHEDULE: configs/continuous/learned/paper.yaml's, with fewer validation episodes) into
outputs/paper/<stamp>/desirability_<example> of the current directory, and train/continuous.py then runs every mode,
the learned ones included, with ``learned_from=`` that run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from common.overrides import override_key

HERE = Path(__file__).resolve().parent
EXAMPLES = ("new_target", "final_cost")
EXPERIMENTS = ["discrete", *(f"{kind}_{name}" for name in EXAMPLES for kind in ("desirability", "continuous"))]
# The default schedule (configs/continuous/learned/paper.yaml) with one reference episode per task instead of
# four: they only validate. Its results are in docs/learned_experiment.md.
MAIN_JOB_SCHEDULE = ["learned.starts.reference_episodes=1"]


# Keys this script sets for each experiment itself: the user's would give every experiment the same.
OWN_KEYS = ("experiment", "hydra.run.dir")


def commands(stamp: str, learned: bool, overrides: list[str] = (), taken: dict[str, list[str]] | None = None) -> dict[str, list[str]]:
    """Each experiment's command line, its ``overrides`` last (``taken``: each experiment's share of
    them, see :func:`taken_overrides`; ``None``: all of them); the learned run of an example lands where
    its closed loop reads it, under the current directory's ``outputs/`` (where Hydra puts the others).
    A key of MAIN_JOB_SCHEDULE in ``overrides`` replaces the schedule's; with ``quick=true`` (which sets
    those keys itself) the schedule is left out."""
    given = {override_key(word): word.split("=", 1)[1] for word in overrides}
    schedule = [] if given.get("quick", "").lower() == "true" else [w for w in MAIN_JOB_SCHEDULE if override_key(w) not in given]
    out = {"discrete": [str(HERE / "discrete.py")]}
    for name in EXAMPLES:
        learned_dir = Path.cwd() / "outputs" / "paper" / stamp / f"desirability_{name}"
        out[f"desirability_{name}"] = [str(HERE / "desirability.py"), f"experiment={name}", f"hydra.run.dir={learned_dir}", *schedule]
        out[f"continuous_{name}"] = [str(HERE / "continuous.py"), f"experiment={name}", *([f"learned_from={learned_dir}"] if learned else [])]
    return {name: [*line, *(overrides if taken is None else taken.get(name, []))] for name, line in out.items()}


def _composes(line: list[str], words: list[str]) -> tuple[bool, str]:
    """Whether the experiment of command ``line`` composes its configuration with ``words``
    (Hydra's ``--cfg job``: nothing runs), and the last line of its error where not."""
    done = subprocess.run([sys.executable, *line, *words, "--cfg", "job"], capture_output=True, text=True)
    lines = done.stderr.strip().splitlines()
    return done.returncode == 0, lines[-1] if lines else f"exit code {done.returncode}"


def taken_overrides(lines: dict[str, list[str]], overrides: list[str]) -> tuple[dict[str, list[str]], dict[str, str]]:
    """Each experiment's share of ``overrides``: those its configuration takes (``quick=true`` and the
    ``learned.*`` keys are not the discrete experiment's, ``controller.*`` only the continuous ones'),
    and for each override that none takes, the first experiment's error. ``lines``: the experiments'
    command lines without the overrides."""
    taken, refused = {}, {}
    for name, line in lines.items():
        if not overrides or _composes(line, list(overrides))[0]:
            taken[name] = list(overrides)
            continue
        taken[name] = []
        for word in overrides:
            ok, error = _composes(line, [word])
            if ok:
                taken[name].append(word)
            else:
                refused.setdefault(word, f"{name}: {error}")
    return taken, {word: error for word, error in refused.items() if not any(word in t for t in taken.values())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=EXPERIMENTS, action="append", help="run only these (repeatable)")
    parser.add_argument("--no-learned", action="store_true", help="skip the learned values (desirability_* runs and learned modes)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="Hydra overrides, each for every experiment whose configuration takes it (checked before any runs), "
                        "e.g. device=cuda dtype=float32")
    args = parser.parse_args()
    bad = [word for word in args.overrides if "=" not in word or word.startswith("-")]
    if bad:
        parser.error(f"overrides must be KEY=VALUE, got {' '.join(bad)}")
    own = [word for word in args.overrides if override_key(word) in OWN_KEYS]
    if own:
        parser.error(f"{' '.join(own)}: this script sets {' and '.join(OWN_KEYS)} for each experiment itself; "
                     "run train/discrete.py, continuous.py or desirability.py directly for another")
    stamp = f"{time.strftime('%Y-%m-%d_%H-%M-%S')}_{os.getpid()}"
    only = [name for name in EXPERIMENTS if name in (args.only or EXPERIMENTS)]  # learned runs before their closed loops
    chosen = [name for name in only if not (args.no_learned and name.startswith("desirability_"))]
    if not chosen:
        parser.error(f"--no-learned skips {' and '.join(only)}, which is all that --only chose: nothing would run")
    if not args.no_learned:
        missing = [f"desirability_{n}" for n in EXAMPLES if f"continuous_{n}" in chosen and f"desirability_{n}" not in chosen]
        if missing:
            parser.error(f"the learned modes of a continuous example need its learned run: add --only {' --only '.join(missing)}, or --no-learned")
    bare = commands(stamp, learned=not args.no_learned, overrides=args.overrides, taken={})  # the schedule as the overrides leave it
    taken, refused = taken_overrides({name: bare[name] for name in chosen}, args.overrides)
    if refused:
        parser.error("; ".join(f"{word}: no experiment takes it ({error})" for word, error in refused.items()))
    for word in args.overrides:
        left = [name for name in chosen if word not in taken[name]]
        if left:
            print(f"{word}: not a key of {', '.join(left)}, which run without it", flush=True)
    for name in chosen:
        print(f"\n=== {name} ===", flush=True)
        done = subprocess.run([sys.executable, *bare[name], *taken[name]])
        if done.returncode:
            print(f"{name} failed with exit code {done.returncode}", file=sys.stderr)
            return done.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Learning benchmark: the training script's default preset over tasks, algorithms and seeds.

Runs ``examples/dreamer_dmwm.py`` for every (task, algo, seed) of the grid, ``--parallel`` at a
time, each with one torch thread, into ``ROOT/<task>_<algo>_s<seed>``; then prints one row per
(task, algo) with the final evaluation return (mean ± std over seeds, each seed's value), the
return at ``--at`` env steps, the consistency at H = 10 and the wall time. A finished run (with
``summary.json``) is read, not rerun; an interrupted one resumes from its checkpoint, so the
command can simply be run again (one killed before its first checkpoint is renamed
``<name>.aborted_<time>`` and started afresh). The budgets among the extra arguments
(``total_env_steps=``, ``max_updates=``) go to resumed runs too, and a finished run whose
counters are below a budget given there is resumed to it (``-- total_env_steps=100000``
continues 50k runs to 100k); every other extra argument only reaches fresh runs.

    python benchmarks/learning.py --root runs/learning      # 2 tasks x 2 algos x 2 seeds
    python benchmarks/learning.py --root runs/learning --tasks cartpole-balance --seeds 0 1 2
    python benchmarks/learning.py --root runs/learning --table-only

Extra arguments after ``--`` go to every run (for example ``-- linn.negatives=4``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "examples" / "dreamer_dmwm.py"
BUDGETS = {"total_env_steps": "env_steps", "max_updates": "updates"}  # override: its counter


def budget_overrides(extra: list[str]) -> list[str]:
    """The ``total_env_steps=`` / ``max_updates=`` overrides among ``extra``."""
    return [o for o in extra if o.split("=")[0] in BUDGETS]


def wants_more(summary: dict, budgets: list[str]) -> bool:
    """Whether a finished run's counters are below one of the ``budgets``."""
    for override in budgets:
        key, value = override.split("=", 1)
        if value.lower() not in ("null", "none") and summary[BUDGETS[key]] < int(value):
            return True
    return False


def run_one(root: Path, task: str, algo: str, seed: int, extra: list[str]) -> Path:
    """Runs (or resumes, or skips) one training run; returns its directory."""
    run_dir = root / f"{task}_{algo}_s{seed}"
    budgets = budget_overrides(extra)
    summary = run_dir / "summary.json"
    if summary.is_file() and not wants_more(json.loads(summary.read_text()), budgets):
        return run_dir
    if (run_dir / "checkpoints" / "last.pt").is_file():
        args = [f"resume={run_dir}", *budgets]
    else:
        if (run_dir / "replay").exists():  # killed before its first checkpoint: keep it aside
            run_dir.rename(
                run_dir.with_name(f"{run_dir.name}.aborted_{time.strftime('%Y%m%d-%H%M%S')}")
            )
        args = [f"env={task}", f"algo={algo}", f"seed={seed}", f"hydra.run.dir={run_dir}", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir.parent / f"{run_dir.name}.out").open("a") as log:
        subprocess.run(
            [sys.executable, str(SCRIPT), "progress=false", *args],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            check=True,
        )
    return run_dir


def return_at(history: list[dict], env_steps: int) -> float | None:
    """Eval return of the last evaluation at or before ``env_steps``."""
    before = [e for e in history if e["env_steps"] <= env_steps]
    return before[-1]["return_mean"] if before else None


def _mean_std(values: list[float]) -> str:
    """``mean ± std`` over seeds; the bare value for one seed (its spread is unknown)."""
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"{statistics.mean(values):.1f} ± {statistics.pstdev(values):.1f}"


def table(root: Path, tasks: list[str], algos: list[str], seeds: list[int], at: int) -> str:
    """Markdown table of the finished runs under ``root``."""
    lines = [
        f"| task | algo | seeds | final return | per seed (at env steps) | "
        f"return at {at // 1000}k | consistency H10 | wall time (min) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task in tasks:
        for algo in algos:
            summaries = []
            for seed in seeds:
                path = root / f"{task}_{algo}_s{seed}" / "summary.json"
                if path.is_file():
                    summaries.append(json.loads(path.read_text()))
            if not summaries:
                continue
            finals = [s["final_return"] for s in summaries]
            # a run that stopped short of `at` has no return there (its last eval is earlier)
            reached = [s for s in summaries if s["env_steps"] >= at]
            at_steps = [r for s in reached if (r := return_at(s["eval_history"], at)) is not None]
            consistency = [s["consistency_by_horizon"].get("10") for s in summaries]
            consistency = [c for c in consistency if c is not None]
            walls = [s["wall_time_s"] / 60 for s in summaries]
            consistency = f"{statistics.mean(consistency):.3f}" if consistency else "-"
            per_seed = ", ".join(
                f"{s['final_return']:.1f} at {s['env_steps'] // 1000}k" for s in summaries
            )
            lines.append(
                f"| {task} | {algo} | {len(summaries)} | {_mean_std(finals)} | "
                f"{per_seed} | {_mean_std(at_steps)} | "
                f"{consistency} | {statistics.mean(walls):.0f} |"
            )
    return "\n".join(lines)


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("runs/learning"))
    parser.add_argument("--tasks", nargs="+", default=["cartpole-swingup", "cartpole-balance"])
    parser.add_argument("--algos", nargs="+", default=["dmwm_ac", "dreamer"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--parallel", type=int, default=2, help="runs at a time (1 thread each)")
    parser.add_argument(
        "--at", type=int, default=50_000, help="env steps of the 'return at' column"
    )
    parser.add_argument("--table-only", action="store_true", help="print the table, run nothing")
    args = parser.parse_args(argv)
    grid = [(t, a, s) for s in args.seeds for t in args.tasks for a in args.algos]
    if not args.table_only:
        start = time.time()
        with ThreadPoolExecutor(args.parallel) as pool:
            futures = [pool.submit(run_one, args.root, *cell, extra) for cell in grid]
            for future in futures:
                print(f"done: {future.result()}", flush=True)
        print(f"grid of {len(grid)} runs: {(time.time() - start) / 60:.0f} min wall")
    text = table(args.root, args.tasks, args.algos, args.seeds, args.at)
    if len(text.splitlines()) == 2:  # the header only
        sys.exit(f"no finished run of this grid (tasks, algos, seeds) under {args.root}")
    print(text)


if __name__ == "__main__":
    main()

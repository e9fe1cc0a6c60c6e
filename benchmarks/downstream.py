"""Downstream RL benchmark (paper Table 2): tasks × methods × seeds at one env-step budget.

    python benchmarks/downstream.py --tasks Lift PickPlaceCan --checkpoint Lift=runs/tvi_lift \\
        --checkpoint PickPlaceCan=runs/tvi_can --seeds 0 1 2 --frames 50000 --out outputs/downstream \\
        -- env.max_steps=200 eval.episodes=20

Each cell runs ``recipes/hier_ddpg.py`` (a run with a finished ``metrics.json`` at the budget is
reused; an interrupted one is resumed). Writes ``<out>/table.md`` (evaluation reward and success
rate, mean ± std over seeds, at the end and before training) and ``<out>/curves_<task>.png``;
prints the tables.
Extra ``key=value`` arguments after ``--`` go to every run; ``--table-only`` tabulates the finished
cells of ``--out`` and runs nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tvirl.rl.curves import plot_learning_curves

METHODS = ("flat_rl", "flat_il", "hrl", "hrl_init", "tvi")
NAMES = {"flat_rl": "Flat RL", "flat_il": "Flat IL + RL", "hrl": "HRL", "hrl_init": "HRL with init", "tvi": "TVI (ours)"}


def run_cell(task: str, method: str, seed: int, args, extra: list[str]) -> dict | None:
    run_dir = Path(args.out) / task / method / f"seed{seed}"
    metrics = run_dir / "metrics.json"
    if metrics.exists() and json.loads(metrics.read_text())["final"]["frames"] >= args.frames:
        return json.loads(metrics.read_text())
    if args.table_only:
        return None
    cmd = [sys.executable, str(ROOT / "recipes" / "hier_ddpg.py"), f"method={method}", f"env.task={task}",
           f"seed={seed}", f"collector.total_frames={args.frames}", f"run_dir={run_dir}", *extra]
    if task in args.checkpoints:
        cmd.append(f"checkpoint={args.checkpoints[task]}")
    if (run_dir / "state.pt").exists():
        cmd.append("resume=true")
    print(" ".join(cmd), flush=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        print(f"FAILED {task}/{method}/seed{seed}:\n{done.stderr[-2000:]}", flush=True)
        return None
    return json.loads(metrics.read_text())


def cell(values: list[float], fmt: str) -> str:
    if not values:
        return "—"
    return f"{np.mean(values):{fmt}} ± {np.std(values):{fmt}} (n={len(values)})"


def table(results: dict, tasks: list[str], methods: list[str], frames: int, index: int = -1) -> str:
    """Evaluation ``index`` of every run's history (-1: the final one, 0: the initialised actor)."""
    when = f"Final evaluation after {frames} env steps" if index == -1 else "Evaluation before training (0 env steps)"
    lines = [f"{when}: reward | success rate, mean ± std over seeds.", "",
             "| Method | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for method in methods:
        row = []
        for task in tasks:
            runs = results.get((task, method), [])
            rewards = [r["history"][index]["eval/reward"] for r in runs]
            success = [r["history"][index]["eval/success_rate"] for r in runs]
            row.append(f"{cell(rewards, '.2f')} \\| {cell(success, '.2f')}")
        lines.append(f"| {NAMES.get(method, method)} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["Lift", "PickPlaceCan"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=50_000, help="env-step budget of every run")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="TASK=PATH",
                        help="TVI run per task (needed by tvi, flat_il, hrl_init; gives all methods their sizes)")
    parser.add_argument("--out", default="outputs/downstream")
    parser.add_argument("--table-only", action="store_true", help="tabulate the finished cells, run nothing")
    args = parser.parse_args(argv)
    args.checkpoints = dict(item.split("=", 1) for item in args.checkpoint)
    results: dict = {}
    for task in args.tasks:
        for method in args.methods:
            for seed in args.seeds:
                metrics = run_cell(task, method, seed, args, extra)
                if metrics is not None:
                    results.setdefault((task, method), []).append(metrics)
        plot_learning_curves({NAMES[m]: [r["history"] for r in results.get((task, m), [])] for m in args.methods},
                             Path(args.out) / f"curves_{task}.png", title=f"{task}: evaluation during training")
    text = table(results, args.tasks, args.methods, args.frames) + "\n" + table(results, args.tasks, args.methods,
                                                                              args.frames, index=0)
    (Path(args.out) / "table.md").write_text(text)
    print(text)
    print(f"table and curves in {args.out}")


if __name__ == "__main__":
    main()

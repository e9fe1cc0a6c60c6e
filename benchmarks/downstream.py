"""Downstream RL benchmark (paper Table 2): tasks × methods × seeds at one env-step budget.

    python benchmarks/downstream.py --tasks Lift PickPlaceCan --checkpoint Lift=runs/tvi_lift \\
        --checkpoint PickPlaceCan=runs/tvi_can --seeds 0 1 2 --frames 5000 --out outputs/downstream \\
        -- eval.episodes=20
    python benchmarks/downstream.py --methods flat_il --frames 0 --demos Lift=lift.hdf5 \\
        --demos PickPlaceBread=bread.hdf5 ... --out outputs/before_rl -- eval.episodes=50   # before RL only

``--tasks`` defaults to all seven tasks (Lift, the easy reference, and the paper's six). Each cell
runs ``recipes/hier_ddpg.py`` (a run with a finished ``metrics.json`` at the budget is reused, an
interrupted one resumed from its ``state.pt``, so an interrupted grid resumes cell by cell and never
reruns a finished cell). ``--frames 0`` is the before-RL grid: every cell initialises its actor
(behaviour cloning, checkpoint) and evaluates it once. Per task: ``--checkpoint TASK=PATH`` (a TVI
run; needed by tvi, gives every method its sizes and, without ``--demos``, its demonstrations),
``--demos TASK=PATH`` (a recorder file, ``recipes/collect_demos.py``: flat_il and hrl_init clone it,
``ddpgfd.*`` replays it), ``--task-arg TASK:key=value`` (any recipe override for that task's cells;
default ``env.max_steps`` 150 for Lift, 300 for the others). Extra ``key=value`` arguments after
``--`` go to every run. Writes ``<out>/table.md`` (evaluation reward and success rate, mean ± std
over seeds, at the end and before training, from the finished cells only) and, after RL,
``<out>/curves_<task>.png``; prints the tables. ``--table-only`` tabulates the finished cells of
``--out`` and runs nothing.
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

from tvirl.envs.tasks import TASK_IDS
from tvirl.rl.curves import plot_learning_curves

TASKS = tuple(TASK_IDS)  # Lift, PickPlace{Bread,Can,Cereal,Milk}, NutAssembly{Round,Square}
METHODS = ("flat_rl", "flat_il", "hrl", "hrl_init", "tvi")
NAMES = {"flat_rl": "Flat RL", "flat_il": "Flat IL + RL", "hrl": "HRL", "hrl_init": "HRL with init", "tvi": "TVI (ours)"}
NEEDS_DEMOS = ("flat_il", "hrl_init")  # they behaviour-clone: a checkpoint's dataset or --demos
MAX_STEPS = {"Lift": 150}  # evaluation/episode length per task; the others DEFAULT_MAX_STEPS
DEFAULT_MAX_STEPS = 300  # PickPlace and NutAssembly demos take 130-170 steps (docs/envs.md)


def cell_dir(out: str | Path, task: str, method: str, seed: int) -> Path:
    return Path(out) / task / method / f"seed{seed}"


def finished(run_dir: Path, frames: int) -> dict | None:
    """The run's metrics if it reached ``frames`` env steps, else None."""
    metrics = run_dir / "metrics.json"
    if not metrics.exists():
        return None
    data = json.loads(metrics.read_text())
    return data if data["final"]["frames"] >= frames else None


def cell_command(task: str, method: str, seed: int, args, extra: list[str]) -> list[str]:
    run_dir = cell_dir(args.out, task, method, seed)
    cmd = [sys.executable, str(ROOT / "recipes" / "hier_ddpg.py"), f"method={method}", f"env.task={task}",
           f"seed={seed}", f"collector.total_frames={args.frames}", f"run_dir={run_dir}"]
    if task in args.checkpoints:
        cmd.append(f"checkpoint={args.checkpoints[task]}")
    if task in args.demos:
        path = Path(args.demos[task])
        cmd += [f"data.path={path}", f"data.name=downstream_{task}_{path.stem}"]  # one stored dataset per file
    task_args = args.task_args.get(task, [])
    if not any(a.startswith("env.max_steps=") for a in task_args + extra):
        cmd.append(f"env.max_steps={MAX_STEPS.get(task, DEFAULT_MAX_STEPS)}")
    cmd += task_args + extra
    if (run_dir / "state.pt").exists():
        cmd.append("resume=true")
    return cmd


def run_cell(task: str, method: str, seed: int, args, extra: list[str]) -> dict | None:
    run_dir = cell_dir(args.out, task, method, seed)
    done = finished(run_dir, args.frames)
    if done is not None or args.table_only:
        return done
    cmd = cell_command(task, method, seed, args, extra)
    print(" ".join(cmd), flush=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        print(f"FAILED {task}/{method}/seed{seed}:\n{proc.stderr[-2000:]}", flush=True)
        return None
    return finished(run_dir, args.frames)


def cell(values: list[float], fmt: str) -> str:
    if not values:
        return "—"
    return f"{np.mean(values):{fmt}} ± {np.std(values):{fmt}} (n={len(values)})"


def table(results: dict, tasks: list[str], methods: list[str], frames: int, index: int = -1) -> str:
    """One row per task, one column per method: evaluation ``index`` of every finished run's
    history (-1: the final one, 0: the initialised actor), reward | success rate."""
    when = (f"Final evaluation after {frames} env steps" if index == -1 and frames > 0
            else "Evaluation before RL (the initialised actor, 0 env steps)")
    lines = [f"{when}: reward \\| success rate, mean ± std over seeds.", "",
             "| Task | " + " | ".join(NAMES.get(m, m) for m in methods) + " |", "|---|" + "---|" * len(methods)]
    for task in tasks:
        row = []
        for method in methods:
            runs = results.get((task, method), [])
            rewards = [r["history"][index]["eval/reward"] for r in runs]
            success = [r["history"][index]["eval/success_rate"] for r in runs]
            row.append(f"{cell(rewards, '.2f')} \\| {cell(success, '.2f')}")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def per_task(parser: argparse.ArgumentParser, items: list[str], flag: str, tasks: list[str], sep: str = "=",
             path: bool = True) -> dict:
    """``TASK<sep>VALUE`` items as {task: value} (paths of the ``tasks`` run checked), or a parser
    error naming the item."""
    out: dict = {}
    for item in items:
        task, _, value = item.partition(sep)
        if not value or task not in TASKS:
            parser.error(f"{flag} {item!r}: expected TASK{sep}VALUE with TASK one of {list(TASKS)}")
        if path and task in tasks and not Path(value).exists():  # other tasks' entries are ignored
            parser.error(f"{flag} {item!r}: {value} does not exist")
        if path:
            out[task] = value
        else:
            out.setdefault(task, []).append(value)
    return out


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=5_000,
                        help="env-step budget of every run; 0: before RL only (initialise and evaluate)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="TASK=PATH",
                        help="TVI run per task (needed by tvi; gives all methods their sizes)")
    parser.add_argument("--demos", action="append", default=[], metavar="TASK=PATH",
                        help="recorder file per task: the demonstrations flat_il and hrl_init clone")
    parser.add_argument("--task-arg", action="append", default=[], metavar="TASK:KEY=VALUE",
                        help="recipe override for one task's cells (e.g. Lift:env.max_steps=200)")
    parser.add_argument("--out", default="outputs/downstream")
    parser.add_argument("--table-only", action="store_true", help="tabulate the finished cells, run nothing")
    args = parser.parse_args(argv)
    if args.frames < 0:
        parser.error(f"--frames {args.frames}: expected >= 0")
    args.checkpoints = per_task(parser, args.checkpoint, "--checkpoint", args.tasks)
    args.demos = per_task(parser, args.demos, "--demos", args.tasks)
    args.task_args = per_task(parser, args.task_arg, "--task-arg", args.tasks, sep=":", path=False)
    if not args.table_only:
        for method in set(args.methods) & {"tvi", *NEEDS_DEMOS}:
            need = args.checkpoints if method == "tvi" else {**args.checkpoints, **args.demos}
            missing = [t for t in args.tasks if t not in need]
            if missing:
                what = "--checkpoint" if method == "tvi" else "--demos or --checkpoint"
                parser.error(f"method {method} needs {what} for every task; missing for {missing}")
    return args, extra


def main() -> None:
    args, extra = parse(sys.argv[1:])
    results: dict = {}
    for task in args.tasks:
        for method in args.methods:
            for seed in args.seeds:
                metrics = run_cell(task, method, seed, args, extra)
                if metrics is not None:
                    results.setdefault((task, method), []).append(metrics)
        if args.frames > 0:
            plot_learning_curves({NAMES[m]: [r["history"] for r in results.get((task, m), [])] for m in args.methods},
                                 Path(args.out) / f"curves_{task}.png", title=f"{task}: evaluation during training")
    text = table(results, args.tasks, args.methods, args.frames)
    if args.frames > 0:
        text += "\n" + table(results, args.tasks, args.methods, args.frames, index=0)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "table.md").write_text(text)
    print(text)
    print(f"table{' and curves' if args.frames > 0 else ''} in {args.out}")


if __name__ == "__main__":
    main()

"""Skill discovery on held-out data: the tvi_offline recipe over seeds, mean ± std of its metrics.

    python benchmarks/skills.py --out outputs/skills --seeds 0 1 2 [--parallel 2] [-- key=value ...]
    python benchmarks/skills.py --out outputs/skills --name paper --seeds 0 1 2 -- preset=paper
    python benchmarks/skills.py --out outputs/skills --table-only

Each seed is one ``recipes/tvi_offline.py`` run in ``<out>/<name>/seed<k>`` (a run with a
``metrics.json`` is reused, so an interrupted benchmark resumes seed by seed). Prints, per
configuration, boundary F1 at ±2 and ±5 steps, the median offset of predicted starts from true
boundaries, options per trajectory, NMI/ARI of the option codes' clusters, open-loop
reconstruction MSE with q's options, and η's own rollouts (MSE, F1) where the model has them;
where the data has named phases (the scripted robosuite demos), each expert transition's share
found within ±2 steps per seed, the false starts per phase and ``<out>/transitions.png``; writes
``<out>/training_curves.png`` (π's action scale, KL per option, log π per step and the MAP option
length per epoch, every run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

COLUMNS = (
    ("F1 ±2", lambda m: m.get("boundary_f1_by_tolerance", {}).get("2")),
    ("F1 ±5", lambda m: m.get("boundary_f1_by_tolerance", {}).get("5")),
    ("offset median", lambda m: (m.get("boundary_offset_quartiles") or [None, None])[1]),
    ("options/traj", lambda m: m.get("options_per_trajectory")),
    ("NMI", lambda m: m.get("nmi")),
    ("ARI", lambda m: m.get("ari")),
    ("MSE (q's options)", lambda m: m.get("reconstruction_mse")),
    ("MSE (η's rollout)", lambda m: m.get("high_level_reconstruction_mse")),
    ("F1 ±2 (η's rollout)", lambda m: m.get("high_level_boundary_f1_2")),
    ("train min", lambda m: m.get("train_minutes")),
)


def run_seed(run_dir: Path, seed: int, overrides: list[str], threads: int) -> dict | None:
    metrics = run_dir / "metrics.json"
    if metrics.exists():
        return json.loads(metrics.read_text())
    resume = ["resume=true"] if (run_dir / "checkpoint.pt").exists() else []
    cmd = [sys.executable, str(ROOT / "recipes" / "tvi_offline.py"), f"seed={seed}", f"run_dir={run_dir}",
           f"threads={threads}", "logger.backend=csv", *overrides, *resume]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OMP_WAIT_POLICY": "PASSIVE"}
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "benchmark.log", "w") as log:
        done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    if done.returncode != 0:
        print(f"{run_dir}: the recipe failed (exit {done.returncode}); see {run_dir / 'benchmark.log'}")
        return None
    return json.loads(metrics.read_text())


def summarise(results: list[dict]) -> dict[str, str]:
    row = {}
    for name, pick in COLUMNS:
        values = [pick(m) for m in results]
        values = [float(v) for v in values if v is not None]
        row[name] = "—" if not values else (
            f"{np.mean(values):.3f} ± {np.std(values):.3f}" if len(values) > 1 else f"{values[0]:.3f}")
    return row


def table(out: Path) -> str:
    lines = ["| configuration | seeds | " + " | ".join(name for name, _ in COLUMNS) + " |",
             "|---" * (len(COLUMNS) + 2) + "|"]
    for config in sorted(p for p in out.iterdir() if p.is_dir()):
        results = [json.loads(m.read_text()) for m in sorted(config.glob("seed*/metrics.json"))]
        if results:
            row = summarise(results)
            lines.append(f"| {config.name} | {len(results)} | " + " | ".join(row.values()) + " |")
    return "\n".join(lines)


def transition_table(out: Path) -> str:
    """Each expert transition's share found within ±2 steps (``boundary_by_transition``), per
    configuration: the mean over seeds, the seeds' values, and the median offset of the nearest start;
    and the false starts (predicted starts near no transition) per phase, mean over seeds."""
    lines = ["| configuration | transition | found (mean over seeds) | per seed | median offset per seed |",
             "|---|---|---|---|---|"]
    for config, (runs, false_starts) in _transitions(out).items():
        phases = sorted({phase for run in false_starts for phase in run})
        starts = {phase: np.mean([run.get(phase, 0) for run in false_starts]) for phase in phases}
        lines.append(f"| {config} | false starts (mean over seeds) | "
                     f"{', '.join(f'{phase} {count:g}' for phase, count in starts.items()) or 'none'} | | |")
        for name in runs[0]:
            found = [run[name]["found"] for run in runs if name in run]
            offsets = [run[name]["median_offset"] for run in runs if name in run]
            lines.append(f"| {config} | {name} | {np.mean(found):.2f} | {' / '.join(f'{v:.2f}' for v in found)} | "
                         f"{' / '.join(f'{v:+.0f}' for v in offsets)} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def _transitions(out: Path) -> dict[str, tuple[list[dict], list[dict]]]:
    """Per configuration, each finished seed's transitions and false starts per phase (only the runs
    whose data names its phases)."""
    found = {}
    for config in sorted(p for p in out.iterdir() if p.is_dir()):
        runs = [json.loads(m.read_text()).get("boundary_by_transition") for m in sorted(config.glob("seed*/metrics.json"))]
        runs = [run for run in runs if run]
        if runs:
            found[config.name] = ([run["transitions"] for run in runs], [run.get("false_starts", {}) for run in runs])
    return found


def plot_transitions(out: Path) -> Path | None:
    """Bars of each transition's share found (mean over seeds, the seeds as dots), one group per
    configuration: where a configuration finds or misses the expert's phases."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    found = _transitions(out)
    if not found:
        return None
    names = list(next(iter(found.values()))[0][0])
    width = 0.8 / len(found)
    fig, ax = plt.subplots(figsize=(1.1 * len(names) + 2, 3.4))
    for k, (config, (runs, _)) in enumerate(found.items()):
        x = np.arange(len(names)) + (k - (len(found) - 1) / 2) * width
        values = np.array([[run.get(name, {}).get("found", np.nan) for name in names] for run in runs])
        ax.bar(x, np.nanmean(values, 0), width, label=f"{config} ({len(runs)} seeds)")
        for seed_values in values:
            ax.plot(x, seed_values, "k.", markersize=3)
    ax.set_xticks(np.arange(len(names)), [name.replace(" -> ", "→\n") for name in names], fontsize=8)
    ax.set_ylabel("share found within ±2 steps")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "transitions.png", dpi=110)
    plt.close(fig)
    return out / "transitions.png"


CURVES = (("action_scale", "π's action scale σ"), ("kl_per_option", "KL per option (nats)"),
          ("log_likelihood_per_step", "log π per step (nats)"), ("map_option_length", "steps per option (MAP)"))


def plot_curves(out: Path) -> Path | None:
    """Per-epoch training curves of every run (the exact estimator's logged diagnostics); a
    diagnostic no run logged (e.g. the KL per option of the exact primitives) gets no panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = sorted(out.glob("*/seed*/logs/tvi_offline/scalars/epoch/joint"))
    curves = [(key, title) for key, title in CURVES if any((run / f"{key}.csv").exists() for run in runs)]
    if not curves:
        return None
    fig, axes = plt.subplots(1, len(curves), figsize=(4 * len(curves), 3.2), squeeze=False)
    for run in runs:
        label = f"{run.parents[4].parent.name}/{run.parents[4].name}"
        for ax, (key, title) in zip(axes[0], curves):
            path = run / f"{key}.csv"
            if path.exists():
                values = np.loadtxt(path, delimiter=",", ndmin=2)
                ax.plot(values[:, 0], values[:, 1], label=label)
                ax.set_title(title, fontsize=9)
                ax.set_xlabel("epoch")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "training_curves.png", dpi=110)
    plt.close(fig)
    return out / "training_curves.png"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    overrides = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--name", default="default", help="configuration name (a folder of --out)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--parallel", type=int, default=1, help="seeds run at once (each with --threads)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--table-only", action="store_true", help="tabulate finished runs, run nothing")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if not args.table_only:
        config = out / args.name
        with ThreadPoolExecutor(args.parallel) as pool:
            list(pool.map(lambda s: run_seed(config / f"seed{s}", s, overrides, args.threads), args.seeds))
    print(table(out))
    transitions = transition_table(out)
    if transitions:
        print(transitions)
        print(f"transitions: {plot_transitions(out)}")
    figure = plot_curves(out)
    if figure is not None:
        print(f"training curves: {figure}")


if __name__ == "__main__":
    main()

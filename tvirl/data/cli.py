"""``tvirl-data``: build (convert), list, summarise and plot stored datasets.

    tvirl-data build recipes/conf/data/roboturk.yaml path=/data/demo.hdf5 name=lift
    tvirl-data build synthetic params.num_trajectories=500
    tvirl-data summary synthetic
    tvirl-data plot synthetic --episode 3 --out traj.png
    tvirl-data list
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from omegaconf import OmegaConf

from tvirl.data.sources import available_sources
from tvirl.data.storage import DemonstrationDataset, data_root, load_dataset
from tvirl.data.summary import plot_trajectory, summary

DEFAULT_PREPROCESSING = [{"name": "normalize"}, {"name": "state_difference_actions"}]


def data_config(spec: str, overrides: list[str]) -> dict:
    """A ``data`` config from a YAML file or a bare source name, with ``key=value`` overrides."""
    if spec.endswith((".yaml", ".yml")):
        if not Path(spec).is_file():
            raise FileNotFoundError(f"config file {spec} does not exist")
        base = OmegaConf.load(spec)
    else:
        base = OmegaConf.create({"source": spec, "name": spec, "preprocessing": DEFAULT_PREPROCESSING})
    config = OmegaConf.merge(base, OmegaConf.from_dotlist(overrides))
    return OmegaConf.to_container(config, resolve=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tvirl-data", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default=None, help="data root (default $TVIRL_DATA_ROOT or ~/.cache/tvirl/datasets)")
    sub = parser.add_subparsers(dest="command", required=True)
    build = sub.add_parser("build", help="convert a source into a stored dataset and print its summary")
    build.add_argument("spec", help="a data config YAML or a source name")
    build.add_argument("overrides", nargs="*", help="key=value overrides (path=..., name=..., params.x=...)")
    show = sub.add_parser("summary", help="print a stored dataset's summary")
    show.add_argument("name")
    plot = sub.add_parser("plot", help="save a PNG of one trajectory with its true skill boundaries")
    plot.add_argument("name")
    plot.add_argument("--episode", type=int, default=0)
    plot.add_argument("--out", default="trajectory.png")
    sub.add_parser("list", help="list stored datasets and available sources")
    args = parser.parse_args(argv)
    try:
        if args.command == "build":
            config = data_config(args.spec, args.overrides)
            if args.root is not None:
                config["root"] = args.root
            print(summary(load_dataset(config)))
        elif args.command == "summary":
            print(summary(DemonstrationDataset(args.name, root=args.root)))
        elif args.command == "plot":
            print(plot_trajectory(DemonstrationDataset(args.name, root=args.root), args.episode, args.out))
        else:
            root = data_root(args.root)
            stored = sorted(p.name for p in root.glob("*") if (p / "metadata.json").is_file()) if root.is_dir() else []
            print(f"stored under {root}: {', '.join(stored) or 'none'}")
            print(f"sources: {', '.join(available_sources())}")
    except (OSError, ValueError, KeyError, IndexError) as err:
        print(f"tvirl-data: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

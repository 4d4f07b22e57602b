"""python -m experiments.minari: copy a metadt-jax dataset to Minari's format and back.

    python -m experiments.minari export --dataset cache/datasets/.../medium.npz \\
        --id point_robot/medium-v0 [--root DIR]
    python -m experiments.minari import --id point_robot/medium-v0 --to medium.npz [--root DIR]

--root defaults to $MINARI_DATASETS_PATH, else ~/.minari/datasets (Minari's own default), so
`minari.load_dataset(ID)` finds an exported dataset. Bad input ends in one `error: ...` line
and exit code 2.
"""
from __future__ import annotations

import argparse
import os
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.minari", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("export", "import"))
    p.add_argument("--id", required=True, help="Minari dataset id, e.g. point_robot/medium-v0")
    p.add_argument("--dataset", help="export: the metadt-jax dataset (.npz) to copy")
    p.add_argument("--to", help="import: the metadt-jax dataset (.npz) to write")
    p.add_argument("--root", default=os.environ.get(
        "MINARI_DATASETS_PATH", os.path.join(os.path.expanduser("~"), ".minari", "datasets")))
    args = p.parse_args(argv)
    from metadt_jax.data.dataset import load_dataset, save_dataset
    from metadt_jax.data.minari_io import export_minari, import_minari
    from metadt_jax.core.errors import USER_ERRORS
    try:
        if args.action == "export":
            if not args.dataset:
                raise ValueError("export needs --dataset PATH.npz")
            path = export_minari(load_dataset(args.dataset), args.id, args.root)
            print(f"exported {args.dataset} to Minari dataset {args.id} ({path})")
        else:
            if not args.to:
                raise ValueError("import needs --to PATH.npz")
            dataset = import_minari(args.id, args.root)
            if os.path.isdir(args.to):
                raise ValueError(f"--to {args.to} is a directory; expected a .npz file path")
            save_dataset(args.to, dataset)
            print(f"imported Minari dataset {args.id} to {args.to}")
    except (ValueError, OSError, *USER_ERRORS) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

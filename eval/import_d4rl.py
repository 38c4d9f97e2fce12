"""Import a D4RL HDF5 file (e.g. hopper-medium-expert-v2.hdf5) into the D4RL Parquet layout.

  python -m eval.import_d4rl hopper-medium-expert-v2.hdf5 out.parquet

Reads `observations`, `actions`, `rewards`, `terminals` and `timeouts` (older files without
`timeouts` split episodes at terminals only, and the last row closes the final episode).
Episode ids are numbered from the terminal/timeout flags.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from . import dataset as ds


def convert(hdf5: Path, out: Path) -> ds.Transitions:
    import h5py

    with h5py.File(hdf5, "r") as f:
        for key in ("observations", "actions", "rewards", "terminals"):
            if key not in f:
                raise KeyError(f"{hdf5}: no dataset {key!r} (keys: {sorted(f.keys())})")
        obs = np.asarray(f["observations"], np.float32)
        act = np.asarray(f["actions"], np.float32)
        rew = np.asarray(f["rewards"], np.float32).reshape(-1)
        term = np.asarray(f["terminals"]).reshape(-1).astype(bool)
        tout = (np.asarray(f["timeouts"]).reshape(-1).astype(bool) if "timeouts" in f
                else np.zeros_like(term))
    n = len(rew)
    if n and not (term[-1] or tout[-1]):
        tout[-1] = True  # the file ends mid-episode: close it as a timeout
    ends = term | tout
    episode_id = np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64) if n else np.zeros(0, np.int64)
    t = ds.Transitions(obs.reshape(n, -1), act.reshape(n, -1), rew, term, tout, episode_id)
    ds.write(t, out, {"source": Path(hdf5).name})
    return t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("hdf5", type=Path)
    ap.add_argument("out", type=Path)
    args = ap.parse_args(argv)
    t = convert(args.hdf5, args.out)
    print(f"{args.out}: {len(t)} transitions, {int(t.episode_id.max()) + 1 if len(t) else 0} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())

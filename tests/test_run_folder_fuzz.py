"""Random orders of runs, ``--resume`` and ``--overwrite`` on one folder, with good and refused input,
single runs and ladders: whatever the order, every call ends with exit 0 or 2, a refused call leaves the
folder byte for byte as it was, a finished run is never rewritten by a resume, and an overwrite leaves
only the new run's files.  A few orders run by default, the whole set under ``-m slow``."""

import json
import random
from pathlib import Path

import pytest

from warp_lbmdem.cli import main

BASE = ["run.output_frames=0", "run.check_interval=100", "run.max_steps=200", "run.min_steps=200"]
INPUTS = {
    "duct": ("poiseuille", BASE),
    "ladder": ("sphere_array_sc", BASE + ["run.resolutions=[6, 8]"]),
    "bad key": ("sphere_array_sc", BASE + ["fluid.tau=0.4"]),
    "bad memory": ("sphere_array_sc", BASE + ["run.resolutions=[6, 8]", "run.memory_limit_gb=0.0001"]),
}
MODES = ("new", "--resume", "--overwrite")


def _snapshot(folder):
    folder = Path(folder)
    if not folder.exists():
        return None
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _order(seed, n=4):
    rng = random.Random(seed)
    return [(rng.choice(sorted(INPUTS)), rng.choice(MODES)) for _ in range(n)]


ORDERS = [_order(s) for s in range(24)]
DEFAULT = {0, 5, 11}  # three orders in the default run: a refused overwrite, a resume of a finished run, a ladder


@pytest.mark.parametrize("i", [pytest.param(i, marks=() if i in DEFAULT else pytest.mark.slow)
                               for i in range(len(ORDERS))])
def test_any_order_of_runs_on_one_folder(i, tmp_path, capsys):
    out = tmp_path / "run"
    finished = None  # (input, results.json bytes) of the run the folder holds
    for what, mode in ORDERS[i]:
        scene, sets = INPUTS[what]
        before = _snapshot(out)
        args = ["run", scene, "--out", str(out), "--quiet"] + [a for s in sets for a in ("--set", s)]
        if mode != "new":
            args.append(mode)
        rc = main(args)
        capsys.readouterr()
        assert rc in (0, 2), (what, mode, rc)
        after = _snapshot(out)
        if rc == 2:
            assert after == before, (what, mode)  # refused: untouched (or still absent)
            continue
        # accepted: a new run (or an overwrite) into a new folder, or an overwrite of a finished run (a resume
        # of a finished run is refused, and these orders never interrupt a run)
        assert mode == "--overwrite" or (mode == "new" and before is None), (what, mode)
        assert what in ("duct", "ladder")
        res = json.loads((out / "results.json").read_text())
        assert res["scene"] == scene and not (out / ".incomplete").exists()
        if mode == "--overwrite":
            kinds = {Path(p).parts[0] for p in after}
            assert ("levels" in kinds) == (what == "ladder")  # only the new run's files
        finished = (what, after["results.json"])
    if finished is not None:
        assert _snapshot(out)["results.json"] == finished[1]

"""Issue 41: seeded fuzzing of the command line with malformed scenes and packing files.

Every case must exit 0 (with finite numbers), 2 (bad input) or 3 (instability) with a message on
stderr; never 1, never a traceback. Scene cases are checked with `lbmdem run --plan` (the scene is
resolved and the run planned, nothing large is allocated); a share of them whose kind is fast
(poiseuille, sphere_array) also run a few steps, and every packing-file case runs a few steps on a
coarse lattice. The generator is seeded: a failure names its case, which reproduces alone
(`pytest tests/test_fuzz_input.py -m "slow or not slow" -k "scene_case and 117"`).

The default run takes a fixed sample of each set that still has every category of its set (every base
scene, every kind of mutation in every section, every packing defect; see `sampled`); the other cases
are marked slow (`pytest -m slow tests/test_fuzz_input.py` runs them).
"""

import io
import json
import math
import random
import zipfile

import numpy as np
import pytest

from warp_lbmdem.cli import main
from warp_lbmdem.scene import SCHEMA, load_scene, packaged_scene_names, scene_to_dict

N_SCENE_CASES = 240
N_RUN_CASES = 24
N_PACKING_CASES = 60

BASES = [n for n in packaged_scene_names()]
FAST_KINDS = ("poiseuille", "sphere_array")
QUIET = ["--quiet"]


# ----------------------------------------------------------------------------- TOML writer (any value)
def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _toml(doc):
    out = []
    for sec, table in doc.items():
        if not isinstance(table, dict):
            out.append(f"{sec} = {_toml_value(table)}")
    for sec, table in doc.items():
        if isinstance(table, dict):
            out.append(f"[{sec}]")
            out += [f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- scene mutations
WRONG = ["text", "", [], [1, 2], [1.0, "a"], {"a": 1}, True, False, 0, -1, 1, 2**63 - 1, -(2**63), 0.0, -0.0,
         1e-300, -1e-300, 1e300, -1e300, float("nan"), float("inf"), -float("inf"), 0.5, 3.5, 1e9, [0.0, 0.0, 0.0],
         [1e300, 1e300, 1e300], [1e-9, 1e-9, 1e-9], [-1.0, 1.0, 1.0], list(range(70)), [4, 4], [64, 4, 8]]


def _near_bounds(f, rng):
    """Values at and just past a numeric key's documented range."""
    out = []
    for attr in ("gt", "ge", "lt", "le"):
        pass
    text = f.allowed
    nums = []
    for tok in text.replace("(", " ").replace(")", " ").replace("[", " ").replace("]", " ").replace(",", " ").split():
        try:
            nums.append(float(tok))
        except ValueError:
            pass
    for b in nums:
        for d in (-1e-12, 0.0, 1e-12, -1.0, 1.0):
            out.append(b + d * max(1.0, abs(b)))
    if not out:
        out = [rng.choice(WRONG)]
    v = rng.choice(out)
    if f.type in ("int", "int_list") and isinstance(v, (int, float)) and math.isfinite(v):
        v = int(round(v))
    if f.type in ("int_list", "float_list"):
        return [v] * rng.randint(1, 4)
    if f.type == "vec3":
        return [v, abs(v) + 1e-3, 1e-3]
    return v


def _table(doc, sec):
    """The section's table to mutate (a section an earlier mutation made a non-table is made one again)."""
    if not isinstance(doc.get(sec), dict):
        doc[sec] = {}
    return doc[sec]


def mutate(base, rng, log=None):
    """1 to 3 mutations of the scene document; ``log`` (a set) collects what kind of mutation of which
    section each was (the categories the default run's sample covers)."""
    doc = {sec: dict(tab) for sec, tab in base.items()}
    keys = sorted(SCHEMA)
    log = set() if log is None else log
    for _ in range(rng.randint(1, 3)):
        r = rng.random()
        key = rng.choice(keys)
        sec, name = key.split(".", 1)
        f = SCHEMA[key]
        if r < 0.35:
            _table(doc, sec)[name] = rng.choice(WRONG)
            log |= {("wrong value", sec)}
        elif r < 0.6 and f.type in ("int", "float", "int_list", "float_list", "vec3"):
            _table(doc, sec)[name] = _near_bounds(f, rng)
            log |= {("near a bound", sec)}
        elif r < 0.7 and f.type == "enum":
            _table(doc, sec)[name] = rng.choice(list(f.choices) + ["nope", "PRESSURE"])
            log |= {("enum", sec)}
        elif r < 0.8:
            _table(doc, sec).pop(name, None)
            log |= {("key removed", sec)}
        elif r < 0.85:
            _table(doc, sec)[name + "_typo"] = 1
            log |= {("misspelt key", sec)}
        elif r < 0.9:
            doc[rng.choice(["flw", "particle", "x"])] = {"a": 1}
            log |= {("unknown section",)}
        elif r < 0.95:
            _table(doc, "scene")["kind"] = rng.choice(["permeability", "packing", "sphere_array", "poiseuille",
                                                       "settling_sphere", "fluidization"])
            log |= {("kind changed",)}
        else:
            doc[sec] = rng.choice([3, "text", [1, 2]])
            log |= {("section not a table", sec)}
    return doc


PLAUSIBLE = ["fluid.tau", "fluid.kinematic_viscosity_m2_s", "fluid.density_kg_m3", "fluid.collision",
             "fluid.precision", "fluid.magic_lambda", "fluid.storage", "fluid.solid_boundary", "fluid.interpolation",
             "flow.hydraulic_gradient", "domain.cells_per_diameter", "particles.solid_fraction", "particles.radius_m",
             "run.convergence_tol"]
EXTREMES = {"fluid.tau": [0.5000001, 0.51, 3.0, 50.0], "fluid.kinematic_viscosity_m2_s": [1e-300, 1e-12, 1e3, 1e300],
            "fluid.density_kg_m3": [1e-300, 1e300], "flow.hydraulic_gradient": [1e-300, 1e-9, 50.0],
            "domain.cells_per_diameter": [4, 5, 16], "particles.radius_m": [1e-300, 1e-9, 10.0],
            "fluid.magic_lambda": [1e-9, 1e3], "particles.solid_fraction": [1e-6, 0.5236],
            "run.convergence_tol": [1e-300, 1e300]}


def plausible(base, rng, log=None):
    """One or two keys at the extremes of (or just inside) their allowed ranges: mostly valid scenes."""
    doc = {sec: dict(tab) for sec, tab in base.items()}
    for key in rng.sample(PLAUSIBLE, rng.randint(1, 2)):
        sec, name = key.split(".", 1)
        f = SCHEMA[key]
        _table(doc, sec)[name] = rng.choice(f.choices) if f.type == "enum" else rng.choice(EXTREMES[key])
        if log is not None:
            log.add(("extreme", key))
    return doc


def _bases():
    out = {}
    for n in BASES:
        d = scene_to_dict(load_scene(n))
        d["scene"].pop("name", None)
        for sec in d.values():
            if isinstance(sec, dict):
                for k in [k for k, v in sec.items() if v is None]:
                    sec.pop(k)
        out[n] = d
    return out


BASE_DOCS = None


def scene_case(i, log=None):
    global BASE_DOCS
    if BASE_DOCS is None:
        BASE_DOCS = _bases()
    log = set() if log is None else log
    rng = random.Random(1000 + i)
    name = rng.choice(sorted(BASE_DOCS))
    log.add(("base", name))
    if rng.random() < 0.04:  # not TOML at all / truncated
        log.add(("not TOML",))
        return name, rng.choice([b"\xff\xfe\x00garbage", b"[fluid\ntau = ", b"tau = 0.8\n[fluid]\ntau = 0.9\n"])
    doc = mutate(BASE_DOCS[name], rng, log)
    if BASE_DOCS[name].get("particles", {}).get("file"):
        _table(doc, "particles")["file"] = BASE_DOCS[name]["particles"]["file"]
    return name, _toml(doc).encode()


def _cover(features):
    """A deterministic subset of the cases whose categories together are every category of the set:
    greedy, the case adding the most categories first (the lowest index on a tie)."""
    need = set().union(*features)
    chosen = []
    while need:
        best = max(range(len(features)), key=lambda i: (len(features[i] & need), -i))
        chosen.append(best)
        need -= features[best]
    return set(chosen)


def sampled(n, features_of):
    """range(n) as parameters: the covering sample runs by default, every other case only under -m slow
    (the ids stay the case numbers, so `-k "scene_case and 117"` still picks one)."""
    features = []
    for i in range(n):
        log = set()
        features_of(i, log)
        features.append(frozenset(log))
    keep = _cover(features)
    return [pytest.param(i, id=str(i), marks=() if i in keep else pytest.mark.slow) for i in range(n)]


def _check(rc, err, case):
    assert rc in (0, 2, 3), f"{case}: exit {rc}\n{err}"
    assert "Traceback" not in err, f"{case}: traceback\n{err}"
    if rc:
        assert "lbmdem:" in err and len(err.strip()) > 20, f"{case}: exit {rc} without a message\n{err}"


@pytest.mark.parametrize("i", sampled(N_SCENE_CASES, scene_case))
def test_scene_case_plans_or_exits_2(i, tmp_path, capsys):
    base, text = scene_case(i)
    path = tmp_path / "s.toml"
    path.write_bytes(text)
    rc = main(["run", str(path), "--plan", "--out", str(tmp_path / "run"), *QUIET])
    err = capsys.readouterr().err
    _check(rc, err, f"scene case {i} (from {base}):\n{text.decode(errors='replace')}")
    assert not (tmp_path / "run").exists() or rc == 0  # a refusal writes nothing


def _fast_case(i, log=None):
    """Scene cases of a fast kind, a few fluid steps each."""
    global BASE_DOCS
    if BASE_DOCS is None:
        BASE_DOCS = _bases()
    log = set() if log is None else log
    rng = random.Random(5000 + i)
    name = rng.choice(["poiseuille", "sphere_array_sc"])
    log.add(("base", name))
    doc = mutate(BASE_DOCS[name], rng, log) if rng.random() < 0.3 else plausible(BASE_DOCS[name], rng, log)
    run = _table(doc, "run")
    run.update(max_steps=40, min_steps=0, check_interval=20, output_frames=1)
    run.pop("resolutions", None)
    dom = doc.get("domain")
    if isinstance(dom, dict) and isinstance(dom.get("cells_per_diameter"), int) and dom["cells_per_diameter"] > 16:
        dom["cells_per_diameter"] = 16
    return name, _toml(doc).encode()


@pytest.mark.parametrize("i", sampled(N_RUN_CASES, _fast_case))
def test_fast_scene_case_runs_or_exits_2_or_3(i, tmp_path, capsys):
    base, text = _fast_case(i)
    path = tmp_path / "s.toml"
    path.write_bytes(text)
    out = tmp_path / "run"
    rc = main(["run", str(path), "--out", str(out), "--device", "cpu", *QUIET])
    err = capsys.readouterr().err
    case = f"fast case {i} (from {base}):\n{text.decode(errors='replace')}"
    _check(rc, err, case)
    if rc == 0:
        res = json.loads((out / "results.json").read_text())
        for key in ("porosity", "wall_time_s"):
            assert res[key] is not None and math.isfinite(res[key]), f"{case}: {key} = {res[key]}"
        if res["kind"] in ("poiseuille", "sphere_array"):
            assert res["k_m_s"] is not None and math.isfinite(res["k_m_s"]) and res["k_m_s"] > 0, case


# ----------------------------------------------------------------------------- packing files
A = 1e-3
R = 0.4e-3


def _bed(nx=4, ny=4, nz=7):
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    x = np.stack([(i + 0.5) * A, (j + 0.5) * A, (k + 0.5) * A], -1).reshape(-1, 3)
    return x, np.full(len(x), R)


def packing_case(i):
    """(bytes of the file, a label): a valid small bed with one to three defects."""
    rng = np.random.default_rng(9000 + i)
    x, r = _bed()
    arrays = {"positions": x.copy(), "radii": r.copy()}
    boxed = rng.random() < 0.5
    if boxed:
        arrays.update(box_lo=np.zeros(3), box_hi=np.array([4 * A, 4 * A, 7.5 * A]), periodic=np.array([True, True, False]))
    labels = ["box"] if boxed else []
    for _ in range(int(rng.integers(1, 4))):
        d = int(rng.integers(0, 22))
        labels.append(d)
        n = len(arrays["positions"]) if hasattr(arrays.get("positions"), "__len__") else 0
        try:
            if d == 0:
                arrays["positions"] = arrays["positions"].astype(float)
                arrays["positions"][int(rng.integers(0, max(n, 1)))] = np.nan
            elif d == 1:
                arrays["radii"] = -np.abs(arrays["radii"])
            elif d == 2:
                arrays["radii"] = np.zeros_like(arrays["radii"])
            elif d == 3:
                arrays["positions"] = np.zeros((0, 3))
                arrays["radii"] = np.zeros(0)
            elif d == 4:
                arrays["positions"] = np.asarray(arrays["positions"])[:, :2]
            elif d == 5:
                arrays["radii"] = np.asarray(arrays["radii"])[:-1]
            elif d == 6:
                arrays["positions"] = np.asarray(arrays["positions"]) * 1e30
            elif d == 7:
                p = np.asarray(arrays["positions"], float).copy()
                p[0] = [0.5 * A, 0.5 * A, 2.0]  # one stray grain 2 m above the bed
                arrays["positions"] = p
            elif d == 8:
                arrays["positions"] = np.asarray(arrays["positions"]) * 0.3  # massive overlap
            elif d == 9:
                arrays["box_lo"], arrays["box_hi"] = np.ones(3), np.zeros(3)
            elif d == 10:
                arrays["porosity"] = np.float64(rng.choice([0.1, 0.99, np.nan, -1.0]))
            elif d == 11:
                arrays["parameters"] = np.asarray("{not json")
            elif d == 12:
                arrays["positions"] = np.asarray(arrays["positions"]).astype(object)
            elif d == 13:
                arrays["radii"] = np.asarray(["a"] * len(np.asarray(arrays["radii"])))
            elif d == 14:
                arrays["region_lo"], arrays["region_hi"] = np.array([0, 0, 5 * A]), np.array([4 * A, 4 * A, 1 * A])
            elif d == 15:
                arrays.pop("positions", None)
            elif d == 16:
                arrays["radii"] = np.asarray(arrays["radii"]) * 1e-12
            elif d == 17:
                arrays["radii"] = np.asarray(arrays["radii"]) * rng.uniform(1.5, 3.0)
            elif d == 18:
                arrays["periodic"] = np.asarray([True] if rng.random() < 0.5 else [1, 0, 0, 1], dtype=object)
            elif d == 19:
                return b"this is not an npz file\n", labels
            elif d == 20:
                buf = io.BytesIO()
                np.savez(buf, **{k: v for k, v in arrays.items()})
                return buf.getvalue()[: len(buf.getvalue()) // 2], labels  # truncated
            elif d == 21:
                arrays["radii"] = np.asarray(arrays["radii"]).reshape(-1, 1)
        except (TypeError, ValueError, IndexError, KeyError):  # a defect that cannot apply after an earlier one
            pass
    buf = io.BytesIO()
    try:
        np.savez(buf, **arrays)
    except Exception:  # an array numpy cannot save without pickling: the pickled file itself
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v, dtype=object) for k, v in arrays.items()})
    return buf.getvalue(), labels


def _packing_features(i, log):
    log.update(packing_case(i)[1])


PACK_SCENE = """[scene]
kind = "permeability"
[particles]
source = "file"
file = "bed.npz"
[domain]
cells_per_diameter = 4
buffer_cells = 2
[run]
max_steps = 30
min_steps = 0
check_interval = 10
output_frames = 0
"""


@pytest.mark.parametrize("i", sampled(N_PACKING_CASES, _packing_features))
def test_packing_case_runs_or_exits_2(i, tmp_path, capsys):
    data, labels = packing_case(i)
    (tmp_path / "bed.npz").write_bytes(data)
    (tmp_path / "s.toml").write_text(PACK_SCENE)
    out = tmp_path / "run"
    rc = main(["run", str(tmp_path / "s.toml"), "--out", str(out), "--device", "cpu", *QUIET])
    err = capsys.readouterr().err
    case = f"packing case {i} (defects {labels})"
    _check(rc, err, case)
    if rc == 2:
        assert "bed.npz" in err or "particles." in err or "domain." in err, f"{case}: names no file or key\n{err}"
    if rc == 0:
        res = json.loads((out / "results.json").read_text())
        assert res["k_m_s"] is not None and math.isfinite(res["k_m_s"]) and res["k_m_s"] > 0, case
        assert 0.0 < res["porosity"] < 1.0, case

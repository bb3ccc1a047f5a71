"""Scene files: every shipped scene validates; every class of mistake is a SceneError naming the key."""

import json
import math
from pathlib import Path

import pytest

from warp_lbmdem.errors import SceneError
from warp_lbmdem.scene import (
    ALTERNATIVES,
    KINDS,
    SCHEMA,
    Scene,
    load_scene,
    packaged_scene_names,
    packaged_scene_path,
    parse_set,
    scene_from_dict,
    scene_reference_markdown,
    scene_to_dict,
    scene_to_toml,
)

SCENES_DIR = Path(__file__).resolve().parents[1] / "scenes"
SHIPPED = sorted(p.stem for p in SCENES_DIR.glob("*.toml"))


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_all_eight_scenes_ship():
    assert set(SHIPPED) >= {
        "default", "permeability_n039", "permeability_n046", "packing",
        "sphere_array_sc", "poiseuille", "settling_sphere", "fluidization",
    }
    assert packaged_scene_names() == SHIPPED


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scene_loads_by_name_and_path(name):
    s = load_scene(name)
    assert isinstance(s, Scene) and s.kind in KINDS and s.name == name
    assert load_scene(SCENES_DIR / f"{name}.toml") == s
    assert s.cell_size_m > 0 and math.isfinite(s.cell_size_m)
    d = scene_to_dict(s)
    json.dumps(d, allow_nan=False)  # JSON-able
    assert scene_from_dict(d) == s  # round trip
    assert load_scene(write_tmp(s)) == s


def write_tmp(scene):
    import tempfile

    p = Path(tempfile.mkdtemp()) / "resolved.toml"
    p.write_text(scene_to_toml(scene))
    return p


def test_scene_values_match_their_purpose():
    assert load_scene("permeability_n039").particles.porosity == 0.39
    n046 = load_scene("permeability_n046")
    assert n046.particles.porosity == 0.46 and n046.material.rolling_friction > 0
    sa = load_scene("sphere_array_sc")
    assert sa.particles.solid_fraction == 0.216 and sa.flow.driver == "body_force"
    assert sa.domain.cells_per_diameter == 16
    ss = load_scene("settling_sphere")
    assert not ss.particles.frozen and ss.domain.lateral == "walls"
    fl = load_scene("fluidization")
    assert not fl.particles.frozen and fl.flow.sign == +1 and fl.domain.flow_axis == "z"
    assert min(fl.flow.gradients) <= 0.2 and max(fl.flow.gradients) >= 1.4
    assert min(fl.flow.gradients) < fl.critical_gradient < max(fl.flow.gradients)
    d = load_scene("default")
    assert d.kind == "permeability" and d.domain.cells_per_diameter == 8 and d.run.max_steps <= 5000
    # the default prints the grid-converged k: each packing's level taken to the limit by the measured model
    assert d.run.resolutions is None and d.run.sample_resolutions == "model" and d.fluid.solid_boundary == "interpolated"
    assert d.fluid.interpolation == "cli" and d.particles.deposition_s is not None
    for name in ("default", "permeability_n039", "permeability_n046", "packing", "fluidization"):
        p = load_scene(name).particles
        assert (p.size_min_m, p.size_max_m) == (0.5e-3, 1.0e-3)  # Wentworth coarse sand


def test_defaults_from_an_empty_file(tmp_path):
    s = load_scene(write(tmp_path, "", "empty.toml"))
    for key, f in SCHEMA.items():
        if key == "flow.driver":  # "auto" resolves to the kind's driver
            assert s.get(key) == "pressure"
        elif key in ALTERNATIVES:  # another way to give a stored key: reads back that key's value
            assert f.default is None and s.get(key) == pytest.approx(
                {"fluid.dynamic_viscosity_pa_s": 1000.0 * 1e-6, "material.density_kg_m3": 2650.0}[key])
        elif key != "scene.name":
            assert s.get(key) == f.default, key
    assert s.name == "empty"
    assert s.fluid.tau == 0.8 and s.fluid.collision == "trt" and s.domain.flow_axis == "z"


def test_d50_from_sieve_curve():
    p = load_scene("packing").particles
    assert p.d50_m == pytest.approx(0.75e-3)
    assert sum(f for _, _, f in p.size_classes()) == pytest.approx(1.0)
    assert load_scene("default").particles.d50_m == pytest.approx(0.75e-3)


# ---- one test per class of mistake -------------------------------------------------


@pytest.mark.parametrize(
    "text, key, fragment",
    [
        ("[domain]\ncels_per_diameter = 8\n", "domain.cels_per_diameter", "unknown key"),
        ("[fluids]\ntau = 0.8\n", "fluids", "unknown section"),
        ("[fluid]\ntau = 0.8\nfoo = 1\n", "fluid.foo", "allowed: fluid.density_kg_m3"),
        ("[run]\nmax_steps = 'abc'\n", "run.max_steps", "must be an integer, got 'abc'"),
        ("[run]\nmax_steps = 3.5\n", "run.max_steps", "must be an integer"),
        ("[particles]\nfrozen = 1\n", "particles.frozen", "must be a boolean"),
        ("[fluid]\ntau = '0.8'\n", "fluid.tau", "must be a number"),
        ("[fluid]\ntau = 0.5\n", "fluid.tau", "must be > 0.5, got 0.5"),
        ("[fluid]\ntau = 0.3\n", "fluid.tau", "must be > 0.5"),
        ("[fluid]\ntau = 25.0\n", "fluid.tau", "must be ≤ 20"),
        ("[fluid]\ntau = nan\n", "fluid.tau", "finite"),
        ("[fluid]\ncollision = 'mrt'\n", "fluid.collision", "must be one of 'trt', 'bgk'"),
        ("[particles]\nsize_min_m = -1e-3\n", "particles.size_min_m", "must be > 0, got -0.001"),
        ("[particles]\nporosity = 0.9\n", "particles.porosity", "must be in [0.2, 0.7], got 0.9"),
        ("[particles]\nporosity = 0.1\n", "particles.porosity", "must be in [0.2, 0.7]"),
        ("[domain]\ncells_per_diameter = 2\n", "domain.cells_per_diameter", "must be ≥ 4, got 2"),
        ("[domain]\ncells_per_diameter = 65\n", "domain.cells_per_diameter", "must be ≤ 64"),
        ("[domain]\nsize_m = [1e-3, 1e-3]\n", "domain.size_m", "list of 3 numbers"),
        ("[domain]\nsize_m = [1e-3, -1e-3, 1e-3]\n", "domain.size_m", "> 0"),
        ("[material]\npoisson_ratio = 0.5\n", "material.poisson_ratio", "in (-1, 0.5)"),
        ("[material]\nrestitution = 0.0\n", "material.restitution", "in (0, 1]"),
        ("[material]\nspecific_gravity = 1.0\n", "material.specific_gravity", "> 1"),
        ("[fluid]\nsolid_subsamples = 17\n", "fluid.solid_subsamples", "≤ 16"),
        ("[flow]\nhydraulic_gradient = 51.0\n", "flow.hydraulic_gradient", "≤ 50"),
        ("[run]\noutput_frames = 10001\n", "run.output_frames", "≤ 10000"),
        ("[particles]\nsize_min_m = 1e-3\nsize_max_m = 0.5e-3\n", "particles.size_max_m", "> particles.size_min_m"),
        ("[particles]\nsource = 'file'\n", "particles.file", "required"),
        ("[particles]\nsource = 'file'\nfile = 'missing.npz'\n", "particles.file", "missing.npz"),
        ("[particles]\nsieve_sizes_m = [0.7e-3, 1e-3]\nsieve_mass_fractions = [1.0]\n", "particles.sieve_mass_fractions", "same length"),
        ("[particles]\nsieve_sizes_m = [0.7e-3, 1e-3]\nsieve_mass_fractions = [0.5, 0.4]\n", "particles.sieve_mass_fractions", "sum to 1"),
        ("[particles]\nsieve_sizes_m = [0.9e-3, 0.7e-3]\nsieve_mass_fractions = [0.5, 0.5]\n", "particles.sieve_sizes_m", "increasing"),
        ("[particles]\nsieve_sizes_m = [0.7e-3]\n", "particles.sieve_sizes_m", "sieve_mass_fractions"),
        ("[run]\nmin_steps = 10\nmax_steps = 5\n", "run.min_steps", "≤ run.max_steps"),
        ("[flow]\ndriver = 'velocity'\n", "flow.driver", "must be one of 'auto', 'pressure', 'body_force'"),
        ("[flow]\ndriver = 'body_force'\n", "flow.driver", "not implemented for scene.kind = 'permeability'"),
        ("[scene]\nkind = 'fluidization'\n[flow]\ndriver = 'body_force'\n", "flow.driver", "'pressure'"),
        ("[scene]\nkind = 'sphere_array'\n[particles]\nsolid_fraction = 0.1\nradius_m = 1e-3\n[domain]\n"
         "lateral = 'periodic'\n[flow]\ndriver = 'pressure'\n", "flow.driver", "'body_force'"),
        ("[scene]\nkind = 'settling_sphere'\n[particles]\nradius_m = 1e-4\n[domain]\nsize_m = [1e-3, 1e-3, 2e-3]\n"
         "[flow]\ndriver = 'pressure'\n", "flow.driver", "no imposed flow"),
        ("[flow]\nvelocity_m_s = 0.01\n", "flow.velocity_m_s", "no longer accepted"),
        ("[scene]\nkind = 'sphere_array'\n", "particles.solid_fraction", "required"),
        ("[scene]\nkind = 'settling_sphere'\n[particles]\nradius_m = 1e-3\n", "domain.size_m", "required"),
        ("[scene]\nkind = 'fluidization'\n[flow]\ndirection = 'backward'\n", "flow.direction", "upward"),
        ("[fluid]\nstorage = 'fluid'\n[particles]\nfrozen = false\n", "fluid.storage", "grains that do not move"),
        ("[scene]\nkind = 'poiseuille'\n[domain]\nsize_m = [1e-3, 1e-3, 1e-3]\n[fluid]\nstorage = 'fluid'\n",
         "fluid.storage", "scene.kind = 'poiseuille'"),
        ("[fluid]\nstorage = 'sparse'\n", "fluid.storage", "must be one of 'auto', 'lattice', 'fluid'"),
        ("fluid = 3\n", "fluid", "must be a table"),
    ],
)
def test_mistakes_name_the_key(tmp_path, text, key, fragment):
    with pytest.raises(SceneError) as err:
        load_scene(write(tmp_path, text))
    msg = str(err.value)
    assert key in msg, msg
    assert fragment in msg, msg


def test_unknown_key_suggests_the_right_one(tmp_path):
    with pytest.raises(SceneError, match="Did you mean 'domain.cells_per_diameter'"):
        load_scene(write(tmp_path, "[domain]\ncels_per_diameter = 8\n"))


def test_driver_auto_resolves_to_the_kind_s_driver(tmp_path):
    assert load_scene("default").flow.driver == "pressure"
    sa = load_scene(write(tmp_path, "[scene]\nkind = 'sphere_array'\n[particles]\nsolid_fraction = 0.1\n"
                                    "radius_m = 1e-3\n[domain]\nlateral = 'periodic'\n"))
    assert sa.flow.driver == "body_force"


def test_a_section_given_as_a_key_is_named_as_a_section():
    with pytest.raises(SceneError, match="'fluid' is a section, not a key: give a key inside it, e.g. 'fluid.") as err:
        load_scene("default", overrides=["fluid=3"])
    assert "Did you mean" not in str(err.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(SceneError, match="cannot read scene file '.*nope.toml'"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(SceneError, match="cannot parse scene file"):
        load_scene(write(tmp_path, "[fluid\ntau = 0.8\n"))
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(bad)
    with pytest.raises(SceneError, match="unknown scene 'no_such_scene'.*default"):
        load_scene("no_such_scene")


def test_packaged_scene_path():
    p = packaged_scene_path("default")
    assert p.name == "default.toml" and p.is_file()
    assert packaged_scene_path("my/own.toml") == Path("my/own.toml")
    assert packaged_scene_path("x.toml") == Path("x.toml")


def test_particle_file_relative_to_scene(tmp_path):
    (tmp_path / "pack.npz").write_bytes(b"")
    s = load_scene(write(tmp_path, "[particles]\nsource = 'file'\nfile = 'pack.npz'\n"))
    assert Path(s.particles.file) == (tmp_path / "pack.npz").resolve()


# ---- overrides ------------------------------------------------------------------


def test_parse_set_literals():
    d = parse_set(["fluid.tau=0.9", "particles.frozen=false", "scene.name=my run", "domain.size_m=[1e-3, 2e-3, 3e-3]",
                   "fluid.collision=bgk", "run.max_steps=100", "particles.size_min_m=.4e-3", "scene.description='x=y'"])
    assert d == {"fluid.tau": 0.9, "particles.frozen": False, "scene.name": "my run",
                 "domain.size_m": [1e-3, 2e-3, 3e-3], "fluid.collision": "bgk", "run.max_steps": 100,
                 "particles.size_min_m": 0.4e-3, "scene.description": "x=y"}
    with pytest.raises(SceneError, match="KEY=VALUE"):
        parse_set(["fluid.tau"])


def test_overrides_apply_and_validate():
    s = load_scene("default", ["fluid.tau=0.9", "fluid.collision=bgk", "particles.count=50"])
    assert (s.fluid.tau, s.fluid.collision, s.particles.count) == (0.9, "bgk", 50)
    assert load_scene("default", {"fluid.tau": 1.1}).fluid.tau == 1.1
    assert load_scene("default", {"fluid": {"tau": 1.2}}).fluid.tau == 1.2
    assert s.with_overrides(["fluid.tau=0.7"]).fluid.tau == 0.7
    with pytest.raises(SceneError, match=r"fluid\.tau must be > 0\.5, got 0\.5"):
        load_scene("default", ["fluid.tau=0.5"])
    with pytest.raises(SceneError, match=r"run\.max_steps must be an integer, got 'abc'"):
        load_scene("default", ["run.max_steps=abc"])
    with pytest.raises(SceneError, match="unknown key 'fluid.taux'"):
        load_scene("default", ["fluid.taux=0.9"])
    with pytest.raises(SceneError, match="particles.porosity must be in"):
        load_scene("default", {"particles.porosity": 0.9})
    with pytest.raises(SceneError, match="unknown section"):
        load_scene("default", ["tau=0.9"])


def test_scene_is_frozen():
    """Every section of a scene, and the scene itself, refuses assignment to its fields (a changed scene is
    made with with_overrides); the refusal names the field, so a misspelt name does not pass for it."""
    import dataclasses

    s = load_scene("default")
    sections = [f.name for f in dataclasses.fields(s)]
    assert {"fluid", "domain", "particles", "flow", "run"} <= set(sections)
    for name in sections:
        with pytest.raises(dataclasses.FrozenInstanceError, match=f"cannot assign to field '{name}'"):
            setattr(s, name, None)
    for name in ("fluid", "domain", "particles", "flow", "run"):
        section = getattr(s, name)
        assert dataclasses.is_dataclass(section)
        for field in dataclasses.fields(section):
            before = getattr(section, field.name)
            with pytest.raises(dataclasses.FrozenInstanceError, match=f"cannot assign to field '{field.name}'"):
                setattr(section, field.name, before)
            assert getattr(section, field.name) is before
    assert s.fluid.tau != 0.9 and s.with_overrides({"fluid.tau": 0.9}).fluid.tau == 0.9


def test_reference_markdown_lists_every_key():
    md = scene_reference_markdown()
    for key in SCHEMA:
        assert f"`{key}`" in md
    assert md.count("\n|") >= len(SCHEMA) + 1


# -- issue 46, item 2: the settling scene's keys are honoured or refused ------------------------------

SETTLE = ("[scene]\nkind = 'settling_sphere'\n[particles]\nradius_m = 7.5e-3\n[domain]\nsize_m = [0.06, 0.06, 0.09]\n")


def test_density_and_viscosity_alternatives_resolve_to_the_same_scene(tmp_path):
    by_gs = load_scene(write(tmp_path, SETTLE + "[material]\nspecific_gravity = 1.12\n[fluid]\ndensity_kg_m3 = 962.0\n"
                                                 "kinematic_viscosity_m2_s = 1.2e-4\n", "a.toml"))
    by_rho = load_scene(write(tmp_path, SETTLE + "[material]\ndensity_kg_m3 = 1120.0\n[fluid]\ndensity_kg_m3 = 962.0\n"
                                                  f"dynamic_viscosity_pa_s = {962.0 * 1.2e-4!r}\n", "b.toml"))
    assert by_rho.material.specific_gravity == pytest.approx(1.12, rel=1e-12)
    assert by_rho.fluid.kinematic_viscosity_m2_s == pytest.approx(1.2e-4, rel=1e-12)
    assert by_rho.get("material.density_kg_m3") == pytest.approx(1120.0) and by_rho.material.density_kg_m3 == pytest.approx(1120.0)
    assert by_rho.fluid.dynamic_viscosity_pa_s == pytest.approx(962.0 * 1.2e-4, rel=1e-12)
    # one resolved value: the alternatives are not stored or written out, the round trip is exact
    d = scene_to_dict(by_rho)
    assert "density_kg_m3" not in d["material"] and "dynamic_viscosity_pa_s" not in d["fluid"]
    assert scene_from_dict(d) == by_rho and by_rho.with_overrides({"fluid.tau": 0.7}).fluid.kinematic_viscosity_m2_s \
        == by_rho.fluid.kinematic_viscosity_m2_s
    # both given and consistent: accepted; an override of one replaces the other from the file
    both = load_scene(write(tmp_path, SETTLE + "[material]\nspecific_gravity = 1.12\ndensity_kg_m3 = 1120.0\n", "c.toml"))
    assert both.material.specific_gravity == pytest.approx(1.12)
    over = load_scene(write(tmp_path, SETTLE + "[material]\nspecific_gravity = 1.12\n", "d.toml"), ["material.density_kg_m3=1500"])
    assert over.material.specific_gravity == pytest.approx(1.5)
    assert by_gs.with_overrides({"fluid.dynamic_viscosity_pa_s": 0.0962}).fluid.kinematic_viscosity_m2_s == pytest.approx(1e-4)


@pytest.mark.parametrize("text, keys", [
    ("[material]\nspecific_gravity = 1.12\ndensity_kg_m3 = 1130.0\n", ("material.density_kg_m3", "material.specific_gravity")),
    ("[fluid]\nkinematic_viscosity_m2_s = 1e-4\ndynamic_viscosity_pa_s = 0.10000001\n",
     ("fluid.dynamic_viscosity_pa_s", "fluid.kinematic_viscosity_m2_s")),
    ("[material]\ndensity_kg_m3 = 900.0\n", ("material.density_kg_m3",)),
    ("[particles]\nrelease_position_m = [0.03, 0.03, 0.085]\n", ("particles.release_position_m", "domain.size_m")),
    ("[particles]\nrelease_position_m = [0.005, 0.03, 0.05]\n", ("particles.release_position_m",)),
    ("[domain]\nlateral = 'periodic'\n", ("domain.lateral",)),
    ("[particles]\nsource = 'file'\nfile = 'p.npz'\n", ("particles.source",)),
])
def test_settling_conflicts_exit_2_naming_the_keys(tmp_path, capsys, text, keys):
    from warp_lbmdem.cli import main
    (tmp_path / "p.npz").write_bytes(b"")
    # the sections of SETTLE and of the case merge: write them as one TOML document
    import tomllib
    doc = tomllib.loads(SETTLE)
    for sec, body in tomllib.loads(text).items():
        doc.setdefault(sec, {}).update(body)
    lines = []
    for sec, body in doc.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {v!r}" for k, v in body.items()]
    path = write(tmp_path, "\n".join(lines).replace("'", '"') + "\n")
    rc = main(["run", str(path), "--plan", "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    for k in keys:
        assert k in err, err


def test_settling_defaults_and_keys_of_other_kinds(tmp_path):
    s = load_scene(write(tmp_path, SETTLE))
    assert s.domain.lateral == "walls"  # the box it builds (closed); an explicit 'periodic' is refused
    assert s.particles.release_position_m is None and s.run.stop_height_m is None
    s2 = s.with_overrides(["particles.release_position_m=[0.03, 0.03, 0.05]", "run.stop_height_m=0.02"])
    assert s2.particles.release_position_m == (0.03, 0.03, 0.05) and s2.run.stop_height_m == 0.02
    for key in ("particles.release_position_m=[0.001, 0.001, 0.001]", "run.stop_height_m=0.01"):
        with pytest.raises(SceneError, match=key.split("=")[0] + ".*only by scene.kind = 'settling_sphere'"):
            load_scene("default", [key])


def test_staircase_surface_is_for_moving_grains_with_bounce_back_interiors(capsys):
    # particles.surface = "bounce_back" (Ladd's staircase of moving grains) is refused where grains do not
    # move (they take fluid.solid_boundary) and with the equilibrium interior; the CLI exits 2 naming the key
    from warp_lbmdem.cli import main

    s = load_scene("settling_sphere", ["particles.surface=bounce_back"])
    assert s.particles.surface == "bounce_back" and load_scene("settling_sphere").particles.surface == "psm"
    with pytest.raises(SceneError, match="particles.surface.*particles.frozen = false.*fluid.solid_boundary"):
        load_scene("default", ["particles.surface=bounce_back"])
    with pytest.raises(SceneError, match="particles.surface.*particles.interior = 'bounce_back'"):
        load_scene("settling_sphere", ["particles.surface=bounce_back", "particles.interior=equilibrium"])
    rc = main(["run", "sphere_array_sc", "--set", "particles.surface=bounce_back", "--plan", "--quiet"])
    assert rc == 2 and "particles.surface" in capsys.readouterr().err

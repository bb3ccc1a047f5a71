"""The benchmarks' scenes at their CUDA default sizes resolve and pass every input check on the CPU,
without allocating a lattice: a bench cannot refuse its own drive or memory plan unseen."""

import pytest

from warp_lbmdem.bench import COUPLED_VISCOSITY_8, bench_gradient, coupled_scenes, fluidization_scene, lattice_bed
from warp_lbmdem.cli import CUDA_SIZES
from warp_lbmdem.memory_plan import plan_memory
from warp_lbmdem.units import MIN_LATTICE_DRIVE, check_lattice_drive

H100 = (80 * 2**30, "cuda:0", True)  # the card the CUDA sizes are stated for, as plan_memory's device_info


def _checked(scene, packing=None):
    i, drho = bench_gradient(scene, packing, margin=1.0)  # the estimate itself, without the bench's margin
    steps = scene.flow.gradient_steps
    assert i == (steps[0] if steps else scene.flow.hydraulic_gradient)  # the scene runs the gradient chosen
    check_lattice_drive(drho, scene.fluid.precision, "flow.hydraulic_gradient", i)  # raises when too weak
    assert drho >= 2.0 * MIN_LATTICE_DRIVE[scene.fluid.precision][0]  # a margin for the packed bed's height
    plan = plan_memory(scene, packing=packing, device_info=H100, levels=[scene.domain.cells_per_diameter])
    plan.check()  # raises SceneError beyond the card's memory


@pytest.mark.parametrize("cpd", [CUDA_SIZES["cells_per_diameter"], 64])
def test_bench_coupled_scenes_resolve_at_the_cuda_sizes(cpd):
    scenes = coupled_scenes(cpd, storage="auto,lattice", solid_boundary="interpolated,psm")
    assert [w for w, _ in scenes] == ["frozen"] * 4 + ["moving"]
    for what, scene in scenes:
        assert scene.domain.cells_per_diameter == cpd
        assert scene.fluid.kinematic_viscosity_m2_s == pytest.approx(COUPLED_VISCOSITY_8 * 8 / cpd)
        assert scene.particles.frozen == (what == "frozen")
        _checked(scene)


def test_bench_fluidization_scene_resolves_at_the_cuda_size():
    scene, packing = fluidization_scene(50_000, 9)
    assert packing.count == 50_000 and scene.flow.gradient_steps == (0.5,)
    _checked(scene, packing)


def test_bench_gradient_is_raised_only_where_the_lattice_needs_it():
    """At the 8 cells/d bench's viscosity and 36 cells/d the default gradient gives a density difference
    below fp32's floor: the bench raises the gradient (Darcy: k and the cost do not depend on it) to the floor × margin;
    fp64 resolves the same drive, so its gradient stays."""
    from warp_lbmdem.scene import load_scene

    sc = load_scene("default", overrides=["domain.cells_per_diameter=36",
                                          f"fluid.kinematic_viscosity_m2_s={COUPLED_VISCOSITY_8}"])
    i, drho = bench_gradient(sc)
    assert i > sc.flow.hydraulic_gradient and drho == pytest.approx(4.0 * MIN_LATTICE_DRIVE["fp32"][0])
    i0, d0 = bench_gradient(sc.with_overrides({"fluid.precision": "fp64"}))
    assert i0 == sc.flow.hydraulic_gradient and d0 == pytest.approx(drho * sc.flow.hydraulic_gradient / i, rel=1e-9)


def test_bench_gradient_estimate_matches_the_built_lattice():
    """The estimate made before any allocation is the density difference the built lattice drives with."""
    from warp_lbmdem.scene import load_scene
    from warp_lbmdem.simulation import Simulation

    pk = lattice_bed(60)
    sc = load_scene("default", overrides=["domain.cells_per_diameter=5", "run.output_frames=0"])
    _, drho = bench_gradient(sc, pk, margin=1.0)
    sim = Simulation(sc, device="cpu", packing=pk)
    built = abs(sim.fluid_model.rho_low - sim.fluid_model.rho_high) / sim.gradient_scale
    assert drho == pytest.approx(built, rel=0.15)


def test_launch_sweep_option_is_checked(capsys):
    """``bench fluidization --launch-sweep``: BLOCK_DIM:MAX_REGISTERS pairs, a bad one exit 2 naming the option."""
    from warp_lbmdem.cli import main, parse_launch_sweep

    assert parse_launch_sweep("128:0, 64:96,256") == [(128, 0), (64, 96), (256, 0)]
    assert parse_launch_sweep(None) is None
    for bad in ("100:0", "128:20", "128:x", "", "128:300"):
        assert main(["bench", "fluidization", "--launch-sweep", bad]) == 2
        assert "--launch-sweep takes BLOCK_DIM:MAX_REGISTERS" in capsys.readouterr().err


def test_a_relaunched_step_kernel_steps_as_before():
    """FluidSolver.set_launch rebuilds the step kernels with another block size and register cap (a CUDA
    probe; on the CPU the same arithmetic): the populations after it are those of the first launch."""
    import numpy as np

    from warp_lbmdem.lbm import FluidModel, FluidSolver

    m = FluidModel(shape=(8, 8, 8), tau=0.8, precision="fp32", periodic=(True, True, True),
                   body_force=(1e-5, 0.0, 0.0), device="cpu")
    out = []
    for launch in (None, (128, 96)):
        s = FluidSolver(m, threads=1)
        if launch:
            s.set_launch(*launch)
            assert (s.block_dim, s.max_registers) == launch
        a, b = m.state(), m.state()
        for _ in range(6):
            s.step(a, b)
            a, b = b, a
        out.append(a.f.numpy().copy())
        s.close()
    np.testing.assert_array_equal(out[0], out[1])
    with pytest.raises(ValueError, match="block_dim"):
        s.set_launch(100, 0)
